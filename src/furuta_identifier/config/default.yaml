# The identification settings: furuta-identify --config FILE, and the identifier node's config:=FILE
# (ros2 run furuta_identifier furuta_identifier --ros-args -p config:=.../default.yaml), which hands the
# file to the same loader, so every key below is honoured. Not a parameter file of the node's own
# parameters (those: config/identifier.yaml); given as --params-file it is refused, naming the node's
# parameters. Every key is optional; an unknown key is an error that names it. Flat form works too:
#   furuta-identify --config my.yaml  with  "population: 40" on its own.
/**:
  ros__parameters:
    optimizer: fogwo          # fogwo | fogwo-literal | gwo | de
    population: 25            # wolves (the paper: 25)
    iterations: 60            # iterations (the paper: 60)
    # memory: 50              # GL memory M, samples, or full memory: full (or 0); M*Ts < 1 s gets a warning.
                              # Unset: furuta_model.params.DEFAULT_MEMORY (50), the one default of every tool
    polish: true              # least-squares polish from the best wolf (false: the paper's protocol)
    polish_max_nfev: 100
    w_theta: 1.0              # Eq. 13 weights
    w_beta: 3.0
    transient: 0.5            # s excluded from cost and metrics
    protocol: free-run        # free-run | multiple-shooting
    horizon: 500              # multiple-shooting segment, samples
    estimate_x0: auto         # first-sample states as nuisances: auto (records not starting at rest), true, false
    # x0_free: [theta, omega, beta, beta_dot]   # which states (default: all four with auto, beta, beta_dot with true)
    # x0_span: {theta: 3.0, omega: 40.0, beta: 1.0, beta_dot: 20.0}   # half-widths of their boxes (auto's defaults)
    checks: true              # refuse training data that cannot determine the parameters
    uncertainty: jacobian     # jacobian | bootstrap | none: standard errors and correlations in result.json
    bootstrap_samples: 20     # re-fits of the bootstrap
    curriculum: false         # gentle experiments (small max |beta|) first, then all
    drift_order: -1           # -1 off, 0 offset, 1 offset + slope on beta per experiment
    starts: 1                 # independent optimizer starts (multi-start)
    workers: 1                # processes (multi-start runs or swarm evaluation)
    bias_mode: zero-phase     # zero-phase | causal (offline bias-corrected figures)
    bias_cutoff: 0.1          # Hz
    restarts: 2               # fresh starts while the weighted training fit is below restart_below_fit
    restart_below_fit: 90.0   # %
