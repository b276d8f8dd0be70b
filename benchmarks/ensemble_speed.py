"""Time one CEM planning step on an RSSM ensemble against one RSSM, in the same run (ratios).

    python benchmarks/ensemble_speed.py                                   # E=5, untrained members of default size
    python benchmarks/ensemble_speed.py --checkpoint outputs/<run>/checkpoint.pt --repeats 10

CEM at the reference settings (N=500, H=5, 50 elites, 5 iterations), batch 1, float32 products, on:

* ``one RSSM``: the ensemble's first member alone (the baseline), doing the same kind of step as the variant
  (with or without the imagined states a terminal value reads);
* ``ts_inf``: each candidate imagined by one member (``propagation=ts_inf``, no terminal value), all members
  in one loop over their stacked weights (``rssm_mpc.models.fused.StackedTrajectorySampling``); ``ts_inf, member
  by member``: the same through one member's fused kernel after the other (``RSSMEnsemble.stacked_ts_inf = False``);
* ``all``: every member on every candidate (no terminal value); ``all, value``: with the states a terminal
  value reads;
* ``all + disagreement``: as ``all``, also computing the per-step disagreement that an uncertainty
  penalty (``planner.uncertainty.penalty``) ranks by (the members' decoders: one RSSM's step has none);
* ``loop, generic, value``: every member on every candidate through the generic (unfused) rollout, one member
  after the other: a plain Python loop over the members.

Each variant is timed alternately with the baseline; the ratio is the median of the per-pair ratios. Name the
CPU beside the figures: the ratios depend on it.
"""

from __future__ import annotations

import argparse
import platform

import torch
from planner_speed import timed_pair  # benchmarks/ is the script's own directory
from tensordict import TensorDict
from torchrl.data import Bounded

from rssm_mpc import RSSMEnsemble, keys, load_checkpoint
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.planners import CEMPlanner


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default=None, help="an RSSMEnsemble checkpoint (default: untrained, E=5)")
    parser.add_argument("--members", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.checkpoint:
        model = load_checkpoint(args.checkpoint)[0]
        if not isinstance(model, RSSMEnsemble):
            raise SystemExit(f"{args.checkpoint} holds a {type(model).__name__}, not an RSSMEnsemble")
    else:
        model = RSSMEnsemble(3, 1, members=args.members).eval()
    single = model.members_list[0]
    spec = Bounded(-2.0, 2.0, (1,))
    settings = dict(optim_steps=5, num_candidates=500, top_k=50)

    def step(m, value=False, uncertainty=None, propagation="all", fused=True, stacked=True):
        if isinstance(m, RSSMEnsemble):
            m.set_propagation(propagation)
        m.fast_path.enabled = fused
        value_module = (lambda td: td.set(keys.VALUE, td[keys.DET_STATE][..., :1])) if value else None
        planner = CEMPlanner(ImaginationEnv(m, spec), 5, value_module=value_module, uncertainty=uncertainty, **settings)
        h, s = m.initial_state(1)
        td = TensorDict({keys.DET_STATE: torch.randn_like(h).tanh(), keys.STOCH_STATE: s}, [1])

        def run():
            m.fast_path.enabled = fused
            if isinstance(m, RSSMEnsemble):
                m.set_propagation(propagation)
                m.stacked_ts_inf = stacked
            with torch.no_grad():
                planner(td.clone())

        return run

    # Each variant against one RSSM doing the same kind of step: without a terminal value a planner needs
    # no imagined states (the fused kernel skips them and the transition after the last action); with one,
    # it needs them. The members' decoders (what disagreement reads) have no counterpart in one RSSM's step.
    plain, with_value = step(single), step(single, value=True)
    variants = {
        "ts_inf": (step(model, propagation="ts_inf"), plain),
        "ts_inf, member by member": (step(model, propagation="ts_inf", stacked=False), plain),
        "all": (step(model), plain),
        "all, value": (step(model, value=True), with_value),
        "all + disagreement": (step(model, uncertainty={"penalty": 1.0}), plain),
        "loop, generic, value": (step(model, value=True, fused=False), with_value),
    }
    print(f"CPU: {cpu_name()}; torch {torch.__version__}, {args.threads} thread(s); E={model.ensemble_size}; "
          f"CEM N=500, H=5, K=50, 5 iterations, batch 1, float32")  # fmt: skip
    print(f"{'variant':<26} {'ms/step':>9} {'one RSSM ms':>12} {'ratio':>7} {'ratio / E':>10}")
    for name, (fn, baseline) in variants.items():
        base_s, var_s, ratio = timed_pair(baseline, fn, args.repeats)
        per_member = ratio / model.ensemble_size
        print(f"{name:<26} {var_s * 1e3:>9.1f} {base_s * 1e3:>12.1f} {ratio:>7.2f} {per_member:>10.2f}")
    single.fast_path.enabled = True
    model.fast_path.enabled = True


if __name__ == "__main__":
    main()
