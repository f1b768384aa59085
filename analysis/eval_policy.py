"""Evaluate the policy a run ended with on many episodes: the checkpoint's SAC actor,
deterministic, from fresh seeded resets in the run's own env and scene.

    python analysis/eval_policy.py RUN_DIR                         # 2 x 100 episodes -> RUN_DIR/eval_policy.json
    python analysis/eval_policy.py RUN_DIR --episodes 500 --seeds 7 8 9 --out /tmp/eval.json

rapid.py's final success is the mean of its last 10 evaluations: 10 episodes each, played by ten
different policies along the way. This asks how good the one policy in checkpoint.pt is, and how
sure that number is: per seed and pooled, the share of episodes with a success at any step (what
rapid.py's evaluations count), with a success at the last step, the mean final progress, and a
95 % Wilson interval for the success rate, and which episodes succeeded (``success_per_episode``,
in reset order: two policies evaluated with the same seeds and --num-envs met the same starts, so
their lists show whether they fail on the same ones). Seed s resets the envs as ``sac.Evaluation`` does (seed
s for the first round of envs, s + num_envs for the next, ...), so seeds far apart (the defaults
10000 and 20000) give disjoint start states, none of them one of rapid.py's own evaluations.

It works for every run with a checkpoint.pt, ``--reward privileged`` ones too (they have no
reward for analysis/audit_reward.py). The envs are the CPU backend's (MuJoCo); a policy trained
on the GPU backend (MuJoCo Warp) meets slightly different contact physics here, so its numbers may
differ a little from the run's own evaluations. A directory without config.json or checkpoint.pt
is an error (status 2).
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "train"))
sys.path.insert(0, str(ROOT / "analysis"))
import common  # noqa: E402
from audit_reward import build_policy, load_run, scene_of  # noqa: E402
from sac import SCENE_DEFAULTS, Evaluation  # noqa: E402

Z95 = 1.959963984540054   # the standard normal's 97.5 % quantile


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate (95 % by default); (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def make_env(env_id: str, num_envs: int, scene: dict):
    """The run's env on the CPU backend, without a camera (the policy reads the state)."""
    import gymnasium
    import franka_pref_envs  # noqa: F401  (registers the ids)

    kwargs = {k: v for k, v in scene.items() if v != SCENE_DEFAULTS[k]}
    return gymnasium.make_vec(env_id, num_envs=num_envs, **kwargs)


def evaluate(run_dir, episodes: int = 100, seeds=(10_000, 20_000), num_envs: int = 50, out=None,
             device: str = "cpu", quiet: bool = False) -> dict:
    t0 = time.time()
    run_dir = pathlib.Path(run_dir)
    config, ckpt = load_run(run_dir)
    dev = common.resolve_device(device)
    state = torch.load(ckpt, map_location=dev, weights_only=False)
    if "sac" not in state:
        raise SystemExit(f"eval_policy: {ckpt} holds no 'sac' state: not a train/rapid.py checkpoint")
    scene = scene_of(config)
    env = make_env(config["env"], min(num_envs, episodes), scene)
    agent = build_policy(config, state, env, dev)
    per_seed = []
    for seed in seeds:
        ev = Evaluation(agent, env, episodes, int(seed))
        r = ev.run()
        hits = round(r["success"] * r["episodes"])
        per_seed.append({"seed": int(seed), **r, "success_ci95": wilson(hits, r["episodes"]),
                         "success_per_episode": [int(x) for x in ev.ever[:episodes]]})
        if not quiet:
            lo, hi = per_seed[-1]["success_ci95"]
            print(f"seed {seed}: success {r['success']:.3f} [{lo:.3f}, {hi:.3f}] over {r['episodes']} episodes, "
                  f"at the last step {r['success_final']:.3f}, final progress {r['final_progress']:.3f}")
    env.close()
    n = sum(s["episodes"] for s in per_seed)
    hits = sum(round(s["success"] * s["episodes"]) for s in per_seed)
    pooled = {"episodes": n, "success": hits / n,
              "success_final": sum(s["success_final"] * s["episodes"] for s in per_seed) / n,
              "final_progress": sum(s["final_progress"] * s["episodes"] for s in per_seed) / n,
              "success_ci95": wilson(hits, n)}
    counters = state.get("counters", {})
    report = {"run": {"dir": str(run_dir), "env": config["env"], "config": config.get("config"),
                      "seed": config.get("seed"), "reward": config.get("reward", "learned"), "scene": scene,
                      "env_steps": counters.get("env_steps"),
                      "final_success_in_run": _final_success(run_dir)},
              "eval": {"backend": "mujoco (CPU)", "device": str(dev), "num_envs": min(num_envs, episodes),
                       "episodes_per_seed": episodes, "deterministic": True,
                       "wall_s": round(time.time() - t0, 1)},
              "per_seed": per_seed, "pooled": pooled}
    out = pathlib.Path(out) if out is not None else run_dir / "eval_policy.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    if not quiet:
        lo, hi = pooled["success_ci95"]
        print(f"pooled: success {pooled['success']:.3f} [{lo:.3f}, {hi:.3f}] over {n} episodes "
              f"(the run's final success: {report['run']['final_success_in_run']}); wrote {out}")
    return report


def _final_success(run_dir: pathlib.Path):
    try:
        return json.loads((run_dir / "summary.json").read_text()).get("final_success")
    except (OSError, ValueError):
        return None


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=pathlib.Path)
    p.add_argument("--episodes", type=int, default=100, help="episodes per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[10_000, 20_000],
                   help="reset seeds, one block of --episodes each")
    p.add_argument("--num-envs", type=int, default=50, help="CPU envs stepped together")
    p.add_argument("--out", type=pathlib.Path, default=None, help="the report (default: RUN_DIR/eval_policy.json)")
    p.add_argument("--device", default="cpu", help="torch device of the policy")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.num_envs < 1:
        p.error("--episodes and --num-envs must be >= 1")
    return evaluate(a.run_dir, a.episodes, a.seeds, a.num_envs, a.out, a.device)


if __name__ == "__main__":
    main()
