"""Every planner's per-episode returns on one checkpoint: a record to compare a change of the planners against.

    python benchmarks/planner_returns.py outputs/<run> --out /tmp/returns_new.json
    python benchmarks/planner_returns.py outputs/<run> --planners icem cem --out /tmp/returns_new.json
    python benchmarks/planner_returns.py --compare /tmp/returns_old.json /tmp/returns_new.json

The planners are found in ``configs/planner/*.yaml``. Each is run with its group's defaults through
``scripts/evaluate.py checkpoint=<run> planner=<name>`` (20 episodes from seeds 1000-1019, one torch thread, no
random baseline), and its per-episode returns and imagined steps per control step are written to ``--out`` (a
JSON file, updated after each planner: a rerun skips what is there). ``--compare`` prints, per planner, whether
two records agree bit for bit, and otherwise the largest per-episode difference. Set ``PYTHONPATH`` to another
checkout to record that checkout's planners with the same command.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def planners() -> list[str]:
    return sorted(p.stem for p in (ROOT / "configs" / "planner").glob("*.yaml"))


def record(checkpoint: str, names: list[str], out: Path, extra: list[str]) -> None:
    results = json.loads(out.read_text()) if out.is_file() else {}
    for name in names:
        if name in results:
            continue
        with tempfile.TemporaryDirectory() as run_dir:
            command = [sys.executable, str(ROOT / "scripts" / "evaluate.py"), f"checkpoint={checkpoint}",
                       f"planner={name}", "threads=1", "eval.random_baseline=false", f"hydra.run.dir={run_dir}",
                       *extra]  # fmt: skip
            done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, env=os.environ.copy())
            if done.returncode != 0:
                print(f"{name}: failed (rc {done.returncode})\n{done.stderr[-2000:]}", file=sys.stderr)
                continue
            result = json.loads((Path(run_dir) / "eval_results.json").read_text())
        results[name] = {"returns": result["planned_returns"],
                         "imagined_steps": result["imagined_steps_per_control_step"],
                         "wall_s": result.get("wall_times")}  # fmt: skip
        mean = sum(result["planned_returns"]) / len(result["planned_returns"])
        print(
            f"{name}: mean {mean:.2f} over {len(result['planned_returns'])} episodes, "
            f"{result['imagined_steps_per_control_step']} imagined steps per control step",
            flush=True,
        )
        out.write_text(json.dumps(results, indent=1))


def compare(a: Path, b: Path) -> bool:
    old, new = json.loads(a.read_text()), json.loads(b.read_text())
    same = True
    for name in sorted(set(old) | set(new)):
        if name not in old or name not in new:
            print(f"{name}: only in {'new' if name in new else 'old'}")
            same = False
            continue
        x, y = old[name]["returns"], new[name]["returns"]
        steps = (old[name]["imagined_steps"], new[name]["imagined_steps"])
        if x == y and steps[0] == steps[1]:
            print(f"{name}: identical ({len(x)} episodes, mean {sum(x) / len(x):.4f}, {steps[0]} imagined steps)")
            continue
        same = False
        worst = max(abs(p - q) for p, q in zip(x, y)) if len(x) == len(y) else float("nan")
        print(
            f"{name}: DIFFERENT: largest per-episode difference {worst:.6g}; means {sum(x) / len(x):.4f} vs "
            f"{sum(y) / len(y):.4f}; imagined steps {steps[0]} vs {steps[1]}"
        )
    return same


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", nargs="?", help="a run directory or its checkpoint.pt")
    parser.add_argument("--planners", nargs="*", default=None, help="default: every configs/planner/*.yaml")
    parser.add_argument("--out", type=Path, help="the JSON record written")
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("OLD", "NEW"))
    args, extra = parser.parse_known_args()  # after --: more evaluate.py overrides
    if args.compare:
        sys.exit(0 if compare(*args.compare) else 1)
    if not args.checkpoint or not args.out:
        parser.error("give a checkpoint and --out (or --compare OLD NEW)")
    extra = [x for x in extra if x != "--"]
    record(args.checkpoint, args.planners or planners(), args.out, extra)


if __name__ == "__main__":
    main()
