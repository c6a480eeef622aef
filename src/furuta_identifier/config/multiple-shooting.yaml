# Closed-loop or balancing data: re-initialise the pendulum from the measurement every 250 samples
# (0.5 s at 500 Hz) so a small error cannot grow into a different swing.
protocol: multiple-shooting
horizon: 250
