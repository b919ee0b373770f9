#!/usr/bin/env python3
"""The zoom-in study's table and curves, from the folder scripts/zoom_study.sh wrote for one
object: a markdown table on stdout (both budgets), and OUT/curves.json in the form
scripts/hours_plot.py draws (median keypoint error, 2D projection and ADD(-S) against hours).

    python3 scripts/zoom_study_report.py ~/.cache/dpvl-runs/study/obj1
    python3 scripts/hours_plot.py ~/.cache/dpvl-runs/study/obj1/curves.json curves.svg
"""
import csv
import json
import os
import re
import struct
import sys

META = "__dpvl_meta__"


def eval_scores(folder):
    """ADD(-S), 2D projection, median keypoint error, vectors within 10 degrees."""
    path = os.path.join(folder, "report.json")
    if not os.path.isfile(path):
        return None
    r = json.load(open(path))
    d = r["diagnostics"]
    return {
        "add": r["report"]["mean_add_s"],
        "proj": r["report"]["mean_projection_2d"],
        "median_px": d.get("median_keypoint_error_px"),
        "within10": d.get("vectors_within_10deg"),
        "recall": d.get("locator_recall"),
    }


def checkpoint_step(path):
    """The step a dpvl checkpoint was saved at, from the metadata tensor in its safetensors."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        begin, end = header[META]["data_offsets"]
        f.seek(8 + n + begin)
        return json.loads(f.read(end - begin))["step"]


def training(folder, batch, step=None):
    """Samples seen, and the held-out vector loss, of the run in `folder`: at its end, or at
    `step` (a piece's checkpoint, when the run went on past it to the samples budget)."""
    log = os.path.join(folder, "log.csv")
    val = os.path.join(folder, "val_log.csv")
    rows = list(csv.DictReader(open(log))) if os.path.isfile(log) else []
    vrows = list(csv.DictReader(open(val))) if os.path.isfile(val) else []
    if step is None:
        step = int(rows[-1]["step"]) + 1 if rows else 0
    vrows = [r for r in vrows if int(r["step"]) <= step]
    return step * batch, (float(vrows[-1]["vector"]) if vrows else None)


def fmt(v, digits=1, suffix=""):
    return "-" if v is None else f"{v:.{digits}f}{suffix}"


def main(out):
    arms = sorted(a for a in os.listdir(out) if os.path.isfile(os.path.join(out, a, "batch")))
    wall, matched, curves = [], [], []
    for arm in arms:
        folder = os.path.join(out, arm)
        batch = int(open(os.path.join(folder, "batch")).read())
        chunks = sorted(
            (int(m.group(1)), os.path.join(folder, e))
            for e in os.listdir(folder)
            if (m := re.fullmatch(r"eval_(\d+)min", e)) and os.path.isdir(os.path.join(folder, e))
        )
        points = []
        for minutes, ev in chunks:
            s = eval_scores(ev)
            if s and s["median_px"] is not None:
                points.append([minutes / 60, s["median_px"], s["proj"], s["add"]])
        if points:
            curves.append({"name": arm, "points": points})
        if chunks:
            minutes, ev = chunks[-1]
            step = checkpoint_step(os.path.join(folder, f"ck_{minutes}min.safetensors"))
            samples, vloss = training(os.path.join(folder, "train"), batch, step)
            wall.append((arm, minutes, samples, samples / (minutes * 60), vloss, eval_scores(ev)))
        for e in sorted(os.listdir(folder)):
            if e.startswith("samples_"):
                samples, vloss = training(os.path.join(folder, e, "train"), batch)
                matched.append((arm, samples, vloss, eval_scores(os.path.join(folder, e, "eval"))))
    head = ("| arm | budget | samples | samples/s | held-out vector loss | vectors within 10 deg "
            "| median keypoint error | 2D projection | ADD(-S) | locator recall |")
    print(head)
    print("|" + " --- |" * 10)
    for arm, minutes, samples, rate, vloss, s in wall:
        s = s or {}
        print(f"| {arm} | {minutes} min | {samples:,} | {rate:.1f} | {fmt(vloss, 3)} "
              f"| {fmt(s.get('within10'), 3)} | {fmt(s.get('median_px'), 1, ' px')} "
              f"| {fmt(s.get('proj'), 0, '%')} | {fmt(s.get('add'), 0, '%')} | {fmt(s.get('recall'), 2)} |")
    for arm, samples, vloss, s in matched:
        s = s or {}
        print(f"| {arm} | {samples:,} samples | {samples:,} | | {fmt(vloss, 3)} "
              f"| {fmt(s.get('within10'), 3)} | {fmt(s.get('median_px'), 1, ' px')} "
              f"| {fmt(s.get('proj'), 0, '%')} | {fmt(s.get('add'), 0, '%')} | {fmt(s.get('recall'), 2)} |")
    json.dump(curves, open(os.path.join(out, "curves.json"), "w"), indent=1)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
