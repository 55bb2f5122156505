"""Reach / stays counts of every check_targets.py output in results/ (for README tables).

    python3 results/summarize.py
"""

import json
from pathlib import Path

RULES = {"Pendulum-v1": (-200.0, 4), "MountainCarContinuous-v0": (90.0, 3)}

for path in sorted(Path(__file__).parent.glob("*.jsonl")):
    groups: dict[str, list] = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        groups.setdefault(json.dumps(r.get("overrides", {}), sort_keys=True), []).append(r)
    for overrides, runs in groups.items():
        env = runs[0]["env"]
        if env not in RULES:  # no target in the issues (InvertedPendulum): list the curves
            for r in runs:
                ev = [round(e["eval/mean_return"]) for e in r["episodes"]]
                print(f"{path.name:45s} {env:26s} {overrides:60s} seed {r['seed']}: {ev}")
            continue
        thr, within = RULES[env]
        reach = stays = 0
        for r in runs:
            ev = [e["eval/mean_return"] for e in r["episodes"]]
            first = next((i for i, v in enumerate(ev) if v >= thr), None)
            reach += first is not None and first + 1 <= within
            stays += first is not None and all(v >= thr for v in ev[first:])
        seeds = sorted(r["seed"] for r in runs)
        print(f"{path.name:45s} {env:26s} {overrides:60s} seeds {seeds}: "
              f"reach {reach}/{len(runs)}, stays {stays}/{len(runs)}")
