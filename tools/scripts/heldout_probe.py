"""Linear probe: how much of the expert's control do a data set's features predict in rooms
they were not fitted on?

    .venv/bin/python tools/scripts/heldout_probe.py DATA_DIR [--view center|depth] [--curve]

Five folds over the trajectories (one room each in RC2 data sets): standardise the
features on the other four fifths, fit a ridge regression to the expert's control, and
print the R² of vx, vz and the yaw rate on the held-out rooms and on the fitted ones. A
negative R² means predicting the training mean does better. `--curve` instead fits on
4, 8, … of the rooms (four random draws each, five other rooms held out) and prints the
mean held-out R² against the number of rooms fitted. Needs numpy and safetensors (both in
the test venv).
"""

import argparse
import json
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

DIMS = {"vx": 0, "vz": 2, "yaw rate": 5}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--view", default="center", choices=["center", "depth"])
    ap.add_argument("--ridge", type=float, default=3000.0)
    ap.add_argument("--curve", action="store_true", help="held-out R² against the number of rooms fitted")
    a = ap.parse_args()
    trajs = json.loads((a.data / "manifest.json").read_text())["trajectories"]
    xs, ys = [], []
    for i, _ in enumerate(trajs):
        feats = load_file(str(a.data / f"feat-{i:04d}.safetensors"))
        x = feats[a.view]
        xs.append(x.reshape(len(x), -1).astype(np.float64))
        ys.append(load_file(str(a.data / f"traj-{i:04d}.safetensors"))["control"].astype(np.float64))
    n = len(xs)
    if n < 5:
        raise SystemExit(f"{a.data}: {n} trajectories, the probe needs at least 5")
    print(f"{a.data} ({a.view}, ridge {a.ridge:g}): R² of " + ", ".join(DIMS))
    show = lambda r: "  ".join(f"{v:+.3f}" for v in r)  # noqa: E731
    if a.curve:
        rng = np.random.default_rng(0)
        for k in range(4, n - 4, 4):
            draws = []
            for _ in range(4):
                perm = rng.permutation(n)
                draws.append(probe(xs, ys, list(perm[5 : 5 + k]), list(perm[:5]), a.ridge)[0])
            print(f"  {k:3} rooms fitted: held out {show(np.mean(draws, 0))}")
        return
    for fold in range(5):
        held = list(range(fold * n // 5, (fold + 1) * n // 5))
        fit = [i for i in range(n) if i not in held]
        r_held, r_fit = probe(xs, ys, fit, held, a.ridge)
        print(f"  fold {fold} (trajectories {held[0]}–{held[-1]}): held out {show(r_held)}   fitted {show(r_fit)}")


def probe(xs: list, ys: list, fit: list, held: list, ridge: float) -> tuple:
    """R² of each of DIMS on the held-out and on the fitted trajectories."""
    xf, yf = np.concatenate([xs[i] for i in fit]), np.concatenate([ys[i] for i in fit])
    xh, yh = np.concatenate([xs[i] for i in held]), np.concatenate([ys[i] for i in held])
    mu, sd = xf.mean(0), xf.std(0) + 1e-6
    a_f, a_h = (xf - mu) / sd, (xh - mu) / sd
    w = np.linalg.solve(a_f.T @ a_f + ridge * np.eye(a_f.shape[1]), a_f.T @ (yf - yf.mean(0)))

    def r2(x: np.ndarray, y: np.ndarray) -> list:
        p = x @ w + yf.mean(0)
        return [1 - ((p[:, d] - y[:, d]) ** 2).sum() / ((y[:, d] - y[:, d].mean()) ** 2).sum() for d in DIMS.values()]

    return r2(a_h, yh), r2(a_f, yf)


if __name__ == "__main__":
    main()
