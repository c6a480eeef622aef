"""Placeholder demo (replaced by the full pipeline)."""
def main() -> int:
    import numpy as np
    from furuta_model import PAPER_PARAMS, simulate
    t = np.arange(15000) * 0.002
    u = 0.5 * np.sin(2 * np.pi * 0.8 * t)
    tr = simulate(PAPER_PARAMS, u)
    print(f"max |beta| = {np.abs(tr.beta).max():.3f} rad")
    return 0
