"""Computes AV2 metrics with the official av2 package on seeded random forecasts and writes them to
tests/data/metrics/av2_reference.json, which tests/metrics.rs compares lanet's metrics against.

The best mode is the endpoint-best (np.argmin over FDE, ties to the lower index); minADE, MR and
brier-minFDE are those of that mode, as the AV2 leaderboard computes them. K=1 keeps the most probable
mode. Run: python3 tests/python/make_metric_reference.py (needs `pip install av2`).
"""
import json
import sys
from pathlib import Path

import numpy as np
from av2.datasets.motion_forecasting.eval import metrics as av2m


def case(rng, k):
    gt = np.cumsum(rng.normal([1.0, 0.0], 0.3, size=(60, 2)), axis=0)
    spread = rng.choice([0.2, 1.0, 4.0])
    fc = gt[None] + np.cumsum(rng.normal(0.0, spread, size=(k, 60, 2)), axis=1) * 0.1
    if rng.random() < 0.2:
        fc[1] = fc[0]  # an exact tie between two modes
    logits = rng.normal(size=k)
    if rng.random() < 0.2:
        logits[:] = 0.0  # equal probabilities
    p = np.exp(logits) / np.exp(logits).sum()
    # Rounded so that the committed JSON stays small; the reference is computed on the rounded values.
    return gt.round(3), fc.round(3), p


def reference(gt, fc, p, top):
    order = np.argsort(-p, kind="stable")[:top]
    order.sort()
    fc, p = fc[order], p[order] / p[order].sum()
    fde = av2m.compute_fde(fc, gt)
    best = int(np.argmin(fde))
    return {
        "min_ade": float(av2m.compute_ade(fc, gt)[best]),
        "min_fde": float(fde[best]),
        "missed": bool(av2m.compute_is_missed_prediction(fc, gt)[best]),
        "brier_min_fde": float(av2m.compute_brier_fde(fc, gt, p)[best]),
    }


def main():
    rng = np.random.default_rng(2026)
    cases = []
    for _ in range(60):
        gt, fc, p = case(rng, 6)
        cases.append({
            "truth": gt.tolist(),
            "trajectories": fc.tolist(),
            "probabilities": p.tolist(),
            "k6": reference(gt, fc, p, 6),
            "k1": reference(gt, fc, p, 1),
        })
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "tests/data/metrics/av2_reference.json")
    out.write_text(json.dumps({"generator": "av2.datasets.motion_forecasting.eval.metrics", "cases": cases}))
    print(f"wrote {len(cases)} cases to {out}")


if __name__ == "__main__":
    main()
