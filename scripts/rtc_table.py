#!/usr/bin/env python3
"""Tabulates scripts/rtc-eval.sh's cells: OUT/rtc.md, OUT/rtc.json and, with python3-pil, OUT/rtc.png.

Usage: rtc_table.py OUT TASK REPLAN "DELAYS" "MODES" (what rtc-eval.sh passes).
"""
import json
import math
import os
import sys

NAMES = {
    "sync": "synchronous",
    "latest": "async latest",
    "average": "temporal ensemble",
    "guided": "guided RTC",
    "trained": "training-time RTC",
}


def wilson(k, n, z=1.96):
    """95% Wilson interval of a success rate, in percent."""
    if n == 0:
        return (0.0, 0.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (100 * max(0.0, c - h), 100 * min(1.0, c + h))


def load(out, modes, delays):
    cells = {}
    for delay in delays:
        for mode in modes:
            path = os.path.join(out, f"{mode}_{delay}.json")
            if not os.path.exists(path):
                continue
            t = json.load(open(path))["totals"]
            n, k = t["episodes"], t["successes"]
            jerk_ratio = t["boundary_jerk"] / t["within_jerk"] if t["within_jerk"] > 0 else 0.0
            cells[(mode, delay)] = {
                "episodes": n, "successes": k, "success_pct": 100.0 * k / n if n else 0.0,
                "ci95_pct": wilson(k, n), "boundary_jerk": t["boundary_jerk"], "within_jerk": t["within_jerk"],
                "jerk_ratio": jerk_ratio, "stood_still_s_per_episode": t["wait_s"] / n if n else 0.0,
                "mean_lead_steps": t.get("mean_lead_steps", 0.0), "late_prefetches": t.get("late_prefetches", 0),
            }
    return cells


def markdown(cells, task, replan, modes, delays):
    lines = [f"Task {task}, replan every {replan} steps; per cell: success (95% interval), boundary/within-chunk "
             "jerk, seconds stood still per episode, mean prefetch lead d (control steps; the RTC delay).", "",
             "| delay | " + " | ".join(NAMES[m] for m in modes) + " |",
             "|---|" + "---|" * len(modes)]
    for delay in delays:
        row = []
        for mode in modes:
            c = cells.get((mode, delay))
            if c is None:
                row.append("-")
                continue
            lo, hi = c["ci95_pct"]
            row.append(f"{c['successes']}/{c['episodes']} ({lo:.0f}-{hi:.0f}%), jerk {c['jerk_ratio']:.2f}x, "
                       f"still {c['stood_still_s_per_episode']:.1f} s" +
                       (f", d {c['mean_lead_steps']:.1f}" if c["mean_lead_steps"] > 0 else ""))
        lines.append(f"| {delay} ms | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def chart(cells, modes, delays, path):
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        print("(python3-pil not installed: no chart; the table is complete)")
        return
    colours = {"sync": (90, 90, 90), "latest": (66, 133, 244), "average": (251, 188, 5), "guided": (234, 67, 53),
               "trained": (52, 168, 83)}
    w, h, left, bottom, top = 760, 360, 50, 60, 30
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    plot_h = h - bottom - top
    group_w = (w - left - 20) / max(1, len(delays))
    bar_w = group_w * 0.8 / max(1, len(modes))
    for pct in range(0, 101, 20):
        y = top + plot_h * (1 - pct / 100)
        d.line([(left, y), (w - 20, y)], fill=(225, 225, 225))
        d.text((8, y - 6), f"{pct}%", fill="black")
    for gi, delay in enumerate(delays):
        x0 = left + gi * group_w + group_w * 0.1
        for mi, mode in enumerate(modes):
            c = cells.get((mode, delay))
            if c is None:
                continue
            x = x0 + mi * bar_w
            y = top + plot_h * (1 - c["success_pct"] / 100)
            d.rectangle([x, y, x + bar_w - 3, top + plot_h], fill=colours[mode])
            d.text((x + 2, min(y, top + plot_h - 12) - 12), f"{c['jerk_ratio']:.2f}", fill="black")
            lo, hi = c["ci95_pct"]
            xm = x + (bar_w - 3) / 2
            d.line([(xm, top + plot_h * (1 - hi / 100)), (xm, top + plot_h * (1 - lo / 100))], fill="black")
        d.text((x0 + group_w * 0.3, top + plot_h + 8), f"{delay} ms", fill="black")
    for mi, mode in enumerate(modes):
        x = left + mi * 140
        d.rectangle([x, h - 22, x + 12, h - 10], fill=colours[mode])
        d.text((x + 16, h - 22), NAMES[mode], fill="black")
    d.text((left, 8), "success per execution mode and injected delay (lines: 95% interval; numbers: boundary/within jerk)", fill="black")
    img.save(path)
    print(f"chart  {path}")


def main():
    out, task, replan, delays, modes = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4].split(), sys.argv[5].split()
    cells = load(out, modes, delays)
    table = markdown(cells, task, replan, modes, delays)
    open(os.path.join(out, "rtc.md"), "w").write(table)
    json.dump({f"{m}_{d}": c for (m, d), c in cells.items()}, open(os.path.join(out, "rtc.json"), "w"), indent=2)
    print(table)
    print(f"table  {os.path.join(out, 'rtc.md')}")
    chart(cells, modes, delays, os.path.join(out, "rtc.png"))


if __name__ == "__main__":
    main()
