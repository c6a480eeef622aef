# Parameters of the identifier node furuta_identifier, with their defaults (every one is declared by the
# node: a key it does not know is refused at start, naming the ones it has):
#   ros2 run furuta_identifier furuta_identifier --ros-args --params-file .../config/identifier.yaml
# The identification settings themselves (population, weights, protocol, ...) are in a furuta-identify
# config file given as config: (config/default.yaml is one).
/**:
  ros__parameters:
    # bag mode: ~/identify runs FOGWO on these bags
    train_bags: [""]
    test_bags: [""]
    optimizer: fogwo
    population: 25
    iterations: 60
    # memory: 50              # GL memory, samples, or full memory: full (or 0); unset:
                              # furuta_model.params.DEFAULT_MEMORY (50)
    seed: 0                   # -1 draws one
    polish: true
    out_dir: furuta_identified
    config: ""                # a furuta-identify --config file (all its keys are honoured)
    model: ""                 # a result.json to predict with
    min_train_fit: 0.0        # %, a worse identification does not replace the model
    # the model predicted with until an identification or a model: replaces it (the paper's Eq. 23)
    alpha: 0.9111
    a: -15.0
    b: 37.1
    gl: 24.83
    d: 0.832
    k: 5.42
    ts: 0.002
    # streaming prediction
    predict: true
    mode: open_loop           # open_loop | horizon | closed_loop
    horizon: 50
    window: 50
    pairing: order            # order | latest
    gap_periods: 5.0
    bias_cutoff: 0.1          # Hz
    input_topic: /furuta/applied_voltage
    controller_file: ""
    references: ""            # a bag of the run: closed_loop mode then forecasts on /furuta/forecast
    lag_budget: 0.05          # s
    on_lag: hold_order        # hold_order | catch_up (drop to the latest when lag_budget is exceeded)
    wait_for_subscribers: 0
    wait_timeout: 20.0        # s
