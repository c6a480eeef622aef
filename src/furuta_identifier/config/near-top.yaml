# For data that passes near the unstable upright (swing-ups, balancing): the free-run cost is
# extremely sensitive to the initial state there. Estimate it, start from the gentle runs, and
# remove a slow drift on beta with the parameters.
identification:
  estimate_x0: true
  x0_free: [beta, beta_dot]
  x0_span: {beta: 0.005, beta_dot: 0.5}
  curriculum: true
  drift_order: 1
