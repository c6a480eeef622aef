# furuta_sim parameters (defaults: the paper's identified model, Eq. 23). Units: SI.
# furuta-graph reads this file too (--sim-params FILE for another): its values are the simulator's in
# every graph run, below the run's own options (--params, --memory, --noise, --sim name=value).
/**:
  ros__parameters:
    alpha: 0.9111          # servo fractional order
    a: -15.0               # servo pole coefficient, s^-alpha (< 0)
    b: 37.1                # servo gain, rad s^-(1+alpha) V^-1
    gl: 24.83              # g*l, s^-2
    d: 0.832               # pendulum damping, s^-1
    k: 5.42                # coupling, s^-1
    # memory: 50           # GL memory, samples, or full memory: full (or 0); unset:
                           # furuta_model.params.DEFAULT_MEMORY (50), the one default of every tool
    model: ""              # a result.json of any identified model, simulated instead of alpha..k, memory
                           # (the paper's structure or the physical one, open loop; read-only)
    theta0: 0.0            # initial state, rad and rad/s
    omega0: 0.0
    beta0: 0.0
    beta_dot0: 0.0
    voltage_limit: 10.0    # command clamp, V
    command_timeout: 0.5   # no command for this long -> 0 V, s
    noise_std: 0.0         # angle noise, rad
    encoder_counts: 0      # counts/rev, 0 = no quantisation
    seed: 0
    rate_hz: 500.0         # read-only once running
    mode: realtime         # realtime | lockstep, read-only once running
