#!/usr/bin/env python3
"""Held-out accuracy against training hours, as an SVG with two panels (median 2D error, and
the 2D projection / ADD(-S) percentages), from a JSON list of runs:
[{"name": "ape", "points": [[hours, median_2d_px, proj_pct, add_pct], ...]}, ...].
Plain Python (no numpy or matplotlib on the development VM).

    python3 scripts/hours_plot.py points.json out.svg
"""
import json
import sys

COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf"]
W, H, PAD = 420, 300, 50


def panel(x0, title, ylabel, series, ymax, hmax):
    """series: [(name, colour, [(hours, value)], dashed)]."""
    out = [f'<g transform="translate({x0},0)">',
           f'<text x="{W / 2}" y="20" text-anchor="middle" font-size="14">{title}</text>',
           f'<line x1="{PAD}" y1="{H - PAD}" x2="{W - 10}" y2="{H - PAD}" stroke="black"/>',
           f'<line x1="{PAD}" y1="30" x2="{PAD}" y2="{H - PAD}" stroke="black"/>',
           f'<text x="{W / 2}" y="{H - 12}" text-anchor="middle" font-size="12">training hours (2-core CPU)</text>',
           f'<text x="14" y="{H / 2}" text-anchor="middle" font-size="12" transform="rotate(-90 14 {H / 2})">{ylabel}</text>']
    sx = lambda h: PAD + (W - 10 - PAD) * h / hmax
    sy = lambda v: H - PAD - (H - PAD - 30) * min(v, ymax) / ymax
    for i in range(5):
        v = ymax * i / 4
        out.append(f'<text x="{PAD - 4}" y="{sy(v) + 4}" text-anchor="end" font-size="10">{v:g}</text>')
        h = hmax * i / 4
        out.append(f'<text x="{sx(h)}" y="{H - PAD + 14}" text-anchor="middle" font-size="10">{h:.2g}</text>')
    for k, (name, colour, pts, dashed) in enumerate(series):
        path = " ".join(f"{sx(h):.1f},{sy(v):.1f}" for h, v in pts)
        dash = ' stroke-dasharray="5,3"' if dashed else ""
        out.append(f'<polyline points="{path}" fill="none" stroke="{colour}" stroke-width="2"{dash}/>')
        for h, v in pts:
            out.append(f'<circle cx="{sx(h):.1f}" cy="{sy(v):.1f}" r="3" fill="{colour}"/>')
        if name:
            out.append(f'<text x="{W - 20}" y="{45 + 14 * k}" text-anchor="end" font-size="11" fill="{colour}">{name}</text>')
    out.append("</g>")
    return out


def main():
    runs = json.load(open(sys.argv[1]))
    hmax = max(p[0] for r in runs for p in r["points"]) * 1.05
    err, pct = [], []
    # With many runs (the zoom-in study's arms) the second panel names each run once: solid
    # is the 2D projection, dashed ADD(-S), as its title says.
    many = len(runs) > 4
    for i, r in enumerate(runs):
        c = COLOURS[i % len(COLOURS)]
        err.append((r["name"], c, [(p[0], p[1]) for p in r["points"]], False))
        pct.append((r["name"] if many else r["name"] + " 2D proj", c,
                    [(p[0], p[2]) for p in r["points"]], False))
        pct.append(("" if many else r["name"] + " ADD(-S)", c,
                    [(p[0], p[3]) for p in r["points"]], True))
    if many:
        pct.sort(key=lambda s: s[0] == "")
    ymax_err = max(p[1] for r in runs for p in r["points"]) * 1.1
    ymax_pct = max(5.0, max(max(p[2], p[3]) for r in runs for p in r["points"]) * 1.2)
    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{2 * W}" height="{H}" font-family="sans-serif">',
           '<rect width="100%" height="100%" fill="white"/>']
    svg += panel(0, "held-out median 2D error", "px", err, ymax_err, hmax)
    title = "2D projection (solid), ADD(-S) (dashed)" if many else "held-out scores"
    svg += panel(W, title, "% of images", pct, ymax_pct, hmax)
    svg.append("</svg>")
    open(sys.argv[2], "w").write("\n".join(svg))


if __name__ == "__main__":
    main()
