# The second controller's QUBE-Servo 2 runs alone (issue 14): ../shared/data/qube-servo2-controller2
# (kp_theta 2, kd_theta 2, kp_alpha 35, kd_alpha 3, tau 50; every imported bag carries it).
#
#   furuta-import-csv --format qube ../shared/data/qube-servo2-controller2/*.csv --out bags/qube2
#   ./run python scripts/discover_real_data.py --config src/furuta_identifier/config/qube-servo2-controller2.yaml \
#         --bags bags/qube2 --out results/qube2-discover
#
# The structure and settings of qube-servo2-both.yaml before each run took its pendulum zero from
# its own lead-in (here the offsets are still fitted per training run); kept as they were, so the
# discovery figures of docs/discrepancy.md, measured with this file, still stand.
real_data:
  protocol: closed-loop          # closed-loop | multiple-shooting | free-run (paper, for comparison)
  structure: physical            # physical (furuta_model._kernels_real) | paper
  # effects of furuta_model.effects switched on (the others are fixed at 0)
  effects:
    - arm_acceleration_coupling  # beta_dd += k_acc theta_dd cos(beta)   (replaces the paper's k omega cos(beta))
    - centrifugal_term           # beta_dd += k_cf omega^2 sin(beta) cos(beta)
    - pendulum_reaction_on_arm   # theta_dd += r_react (cos(beta) beta_dd - sin(beta) beta_dot^2)
    - arm_coulomb_friction       # u -= c_arm tanh(omega / 0.05)
    - pendulum_coulomb_friction  # beta_dd -= c_pend tanh(beta_dot / 0.05)
    - gravity_offset             # -gl sin(beta - grav_off)
    - input_offset               # u += u_off
    - input_delay                # u(t - delay), linear interpolation between samples
    # chosen by cross-validation over the training runs (scripts/cv_real_structure.py, docs/real-data.md):
    - arm_spring                 # u -= k_th theta: a torque pulling the arm to theta = 0 (cable, tilted base)
    - arm_friction_transition    # arm friction c_arm tanh(omega / v_arm) with v_arm fitted (0.05 rad/s otherwise)
    - base_tilt                  # -gl sin(beta - grav_off - g_th theta): the upright moves with the arm angle
  delay: 0.004                   # s: start value of the fitted input delay (2 samples)
  start_time: 0.5                # s: predictions and scores start here (after the saturated start)
  # Used only for experiments that carry no controller (every imported qube bag carries its own,
  # from the controller.toml beside the CSVs). Same keys as that file.
  controller: {kp_theta: 2.0, kd_theta: 2.0, kp_alpha: 35.0, kd_alpha: 3.0, tau: 50.0, u_max: 10.0}
  smoothing:
    accel_cutoff: 12.0           # Hz: arm acceleration driving the pendulum, pendulum rates
    velocity_cutoff: 30.0        # Hz: arm rate as initial state
  multiple_shooting:
    pendulum_horizon: 50         # samples (0.1 s)
    servo_horizon: 100           # samples (0.2 s)
    initial_angle: smoothed      # window start angles from the smoothed signals (measured | smoothed)
  closed_loop:
    curriculum: [250, 1000, 3000, null]   # restart horizons fitted in turn; null = one run from 0.5 s
    max_nfev: 40
    w_theta: 1.0
    w_beta: 10.0
    per_run: [u_off, grav_off]   # one value per training run, as in qube-servo2-both.yaml
  bounds:                        # this machine: gl ~ 114 from physics, above the paper's bound of 80
    a: [-30.0, -0.01]
    b: [1.0, 100.0]
    gl: [20.0, 300.0]
    d: [0.0, 5.0]
    k_acc: [-5.0, 5.0]
    k_cf: [-5.0, 5.0]
    r_react: [-2.0, 2.0]
    c_arm: [0.0, 1.0]
    c_pend: [0.0, 5.0]
    u_off: [-0.5, 0.5]
    delay: [0.0, 0.02]
    grav_off: [-0.2, 0.2]
    k_th: [-2.0, 2.0]
    v_arm: [0.01, 3.0]
    g_th: [-0.2, 0.2]
  data: ../shared/data/qube-servo2-controller2
  # Fixed split by file order: the first 5 of the 8 runs train, the last 3 are held out (never tuned on).
  split:
    train:
      - qube_20230915T144857_636_229_709
      - qube_20230915T145101_045_292_710
      - qube_20230915T145411_659_365_854
      - qube_20230915T145635_124_330_644
      - qube_20230915T145906_623_442_132
    test:
      - qube_20230915T151946_676_881_536
      - qube_20230915T152155_095_421_383
      - qube_20230915T152611_935_458_958
