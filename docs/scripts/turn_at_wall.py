#!/usr/bin/env python3
"""Where RC1 flights go wrong (docs/results.md, issue 23): for each student flight, its x
2 m before the dividing wall (y = -2.4; the wall stands at y = -0.4) against the expert's
from the same start, so that a flight that turns the right way but too little shows apart
from one that does not read the image.

    crossroom-sitl fly-expert --set rc1 --out out/expert-rc1
    docs/scripts/turn_at_wall.py out/expert-rc1 EVAL_DIR_OR_SCORES_JSON...

An argument is a `crossroom eval` output directory (its flights/*/rc1_N.csv) or a
`scores.json` that `crossroom reproduce` keeps beside each trained row.
"""
import csv
import glob
import json
import os
import sys

Y = -2.4


def x_at(points):
    """x where the flight first reaches y = Y, else where it ended."""
    for x, y, _ in points:
        if y >= Y:
            return x
    return points[-1][0]


def csv_points(path):
    return [(float(r["x"]), float(r["y"]), r["status"]) for r in csv.DictReader(open(path))]


def flights(arg):
    """(room index, points) of every flight an argument holds."""
    if arg.endswith(".json"):
        for f in json.load(open(arg))["flights"][0]:
            rows = f["trajectory"]["rows"]
            pts = [(r["pose"]["position"][0], r["pose"]["position"][1], r["status"]) for r in rows]
            yield int(f["room"].split(":")[1]), pts
    else:
        for p in glob.glob(os.path.join(arg, "flights", "*", "rc1_*.csv")):
            yield int(p.rsplit("_", 1)[1][:-4]), csv_points(p)


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    expert = {}
    for p in glob.glob(os.path.join(sys.argv[1], "rc1-*-x+0.0_z1.5.csv")):
        expert[int(os.path.basename(p).split("-")[1])] = x_at(csv_points(p))
    if len(expert) != 18:
        sys.exit(f"{sys.argv[1]}: expected the expert's 18 RC1 flights from the test start, found {len(expert)}")
    print(f"expert: mean |x| at y = {Y}: {sum(map(abs, expert.values())) / 18:.2f} m")
    for arg in sys.argv[2:]:
        got = sorted(flights(arg))
        if not got:
            sys.exit(f"{arg}: no RC1 flights found")
        crossed = sum(pts[-1][2] == "crossed" for _, pts in got)
        side = sum((x_at(pts) > 0) == (expert[n] > 0) for n, pts in got)
        xs = [abs(x_at(pts)) for _, pts in got]
        print(
            f"{arg}: crossed {crossed}/{len(got)}, on the expert's side {side}/{len(got)}, "
            f"mean |x| {sum(xs) / len(xs):.2f} m (max {max(xs):.2f})"
        )


if __name__ == "__main__":
    main()
