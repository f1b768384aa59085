"""When would each stability rule have frozen this run? An offline replay of a run's reward
training, round by round, on its own labels and anchors, checked by every ``--stability-frames``
mode at once.

    python analysis/stability_replay.py RUN_DIR                 # -> RUN_DIR/stability_replay.json
    python analysis/stability_replay.py RUN_DIR --out /tmp/replay.json --seed 1
    python analysis/stability_replay.py RUN_DIR --device cuda --until-steps 300000   # a long run, on a GPU

The run directory is one that train/rapid.py wrote (config.json, labels.jsonl,
labels/round_NNNN.npz, checkpoint.pt) with the stability check on (its anchors are replayed) or,
without it, with ``--reward-centre anchors``: its centring frames are picked the same way
(evenly spaced over the buffer, at the first trained update instead of the first labelling), so
"when would this unfrozen run have frozen" can be asked too (``run.anchors`` says which).
A fresh reward ensemble, built as the run's (head, learning rate, epochs, minibatch, early stop
from config.json), is trained as rapid.py trains it: nothing on round 0 (unless the run had
``--train-first-round``), then after every round on every answered pair so far. After each
update one ``StabilityMonitor`` per mode (the run's rho, delta and patience; scale-free under the
linear head) checks the update:

  anchors               the anchors only (the paper's rule)
  anchors+labels        the anchors and every labelled image so far
  anchors+labels+round  the same, and the round's new images scored before the update too (their
                        own delta must pass)

All modes see the same sequence of models, so the rounds at which they freeze compare the rules
and nothing else. The models are not the run's own (the minibatch shuffles are drawn afresh, and
a mode that freezes would have stopped the run's labelling there): the replay answers "which rule
would have let this run's labels through for longer", not "what the run would have done".

The JSON holds ``run`` (env, config, the run's own freeze step), ``modes``, ``rounds`` (per round:
env steps, answered and valid pairs, pairs with a success on either side, the fit's accuracy,
and each mode's rho, delta, delta_round, stable, streak), and ``frozen`` (per mode: the round and
env steps of the freeze, or null).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "train"))
sys.path.insert(0, str(ROOT / "analysis"))
import common  # noqa: E402
import rundata  # noqa: E402
import components  # noqa: E402
from components import IMAGE_SIZE  # noqa: E402

MODES = components.STABILITY_FRAMES


class ReplayError(RuntimeError):
    pass


def load(run_dir: pathlib.Path) -> tuple[dict, torch.Tensor, str]:
    """config.json, the anchor images to replay the check on, and where they came from
    (ReplayError if there are none): the run's stability anchors, or, for a run without
    ``--stability`` that centred its reward (``--reward-centre anchors``), its centring frames,
    which were picked the same way (evenly spaced over the buffer) at its first trained update."""
    config = rundata.read_json(run_dir / "config.json")
    if config is None:
        raise ReplayError(f"{run_dir} has no (readable) config.json: not a run directory of train/rapid.py")
    centred = config.get("reward_centre") == "anchors"
    if not config.get("stability") and not centred:
        raise ReplayError(f"{run_dir} ran without --stability and without --reward-centre anchors: "
                          "it has no anchors to replay the check on")
    ckpt = run_dir / "checkpoint.pt"
    if not ckpt.exists():
        raise ReplayError(f"{run_dir} has no checkpoint.pt (the anchors live in its stability or centring state)")
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    if config.get("stability"):
        anchors, source = (state.get("stability") or {}).get("anchor_images"), "stability anchors"
    else:
        anchors, source = state.get("centre_images"), "centring frames (the run had no stability check)"
    if anchors is None:
        raise ReplayError(f"{ckpt} holds no {source.split(' (')[0]} (the run stopped before its first reward update)")
    return config, anchors, source


def round_stats(run_dir: pathlib.Path) -> dict[int, dict]:
    """Per round of labels.jsonl: env steps, answered and valid pairs, pairs with a success."""
    out: dict[int, dict] = {}
    for rec in rundata.read_jsonl(run_dir / "labels.jsonl")[0]:
        row = out.setdefault(int(rec["round"]), {"env_steps": rec.get("env_steps"), "pairs": 0, "valid": 0,
                                                  "success_pairs": 0})
        row["pairs"] += 1
        row["valid"] += int(rec["label"]) >= 0
        row["success_pairs"] += bool(rec.get("success_a")) or bool(rec.get("success_b"))
    return out


def replay(run_dir, seed: int = 0, modes=MODES, out=None, quiet: bool = False, device: str = "cpu",
           until_steps: int | None = None) -> dict:
    """``device``: where the fresh ensemble trains (a run that labelled to its end retrains on
    thousands of pairs every round: hours on a CPU, minutes on a GPU). ``until_steps``: replay only
    the rounds labelled at or before that many env steps (None: all of them)."""
    from reward_model import RewardEnsemble

    run_dir = pathlib.Path(run_dir)
    if until_steps is not None and until_steps <= 0:
        raise ReplayError(f"--until-steps must be > 0, got {until_steps}")
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ReplayError(f"--device {device!r}: {e}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ReplayError("--device cuda: this machine has no CUDA device")
    config, anchors, anchor_source = load(run_dir)
    anchors = anchors.to(device)
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        raise ReplayError(f"unknown stability modes {unknown}; choose from {list(MODES)}")
    stats = round_stats(run_dir)
    store = components.LabelStore(common.RunDir(run_dir), device=device)
    rounds = sorted(r for r in stats if store.has_round(r)
                    and (until_steps is None or (stats[r]["env_steps"] or 0) <= until_steps))
    if len(rounds) < 2:
        raise ReplayError(f"{run_dir} has {len(rounds)} label round(s) on disk"
                          + (f" up to {until_steps} env steps" if until_steps is not None else "")
                          + "; a replay needs at least 2")
    torch.manual_seed(seed)
    ens = RewardEnsemble(3, IMAGE_SIZE, lr=config.get("reward_lr", 3e-4), device=device, seed=seed,
                         output=config.get("reward_output", "tanh"),
                         label_noise=config.get("reward_label_noise", 0.0))   # the run's loss
    monitors = {}
    for m in modes:
        mon = components.StabilityMonitor(int(config.get("anchors", 512)), config.get("stability_rho", 0.99),
                                     config.get("stability_delta", 0.025), int(config.get("stability_patience", 2)),
                                     scale_free=config.get("reward_output", "tanh") == "linear")
        mon.anchor_images = anchors
        monitors[m] = mon
    rng = np.random.default_rng(seed)
    first = 0 if config.get("train_first_round") else 1
    frozen = {m: None for m in modes}
    rows = []
    for r in rounds[first:]:
        ia, ib, y = store.dataset(range(r + 1))
        frames = torch.stack([ia, ib], 1).flatten(0, 1)
        row = {"round": r, **stats[r]}
        for m, mon in monitors.items():
            if m == "anchors+labels+round" and frozen[m] is None:
                mon.prime(ens, frames)
        fit = ens.train_round(ia, ib, y, epochs=int(config.get("reward_epochs", 5)),
                              batch_size=int(config.get("reward_batch", 64)),
                              early_stop_acc=config.get("reward_early_stop", 0.97), rng=rng)
        row["fit_acc"] = None if fit.get("acc") is None else round(float(fit["acc"]), 4)
        if stats[r]["valid"] == 0:        # the loop's rule: a round with nothing new to learn is no check
            for m, mon in monitors.items():
                if frozen[m] is None:
                    mon.skip(None, "no valid label this round")
            row["skipped"] = "no valid label this round"
            rows.append(row)
            continue
        for m, mon in monitors.items():
            if frozen[m] is not None:
                continue
            freeze = mon.observe(ens.reward(mon.frames(None if m == "anchors" else frames), centred=False))
            row[m] = {k: mon.last.get(k) for k in ("rho", "delta", "delta_round", "stable", "streak")}
            if freeze:
                frozen[m] = {"round": r, "env_steps": stats[r]["env_steps"]}
        rows.append(row)
        if not quiet:
            cells = " | ".join(f"{m}: " + ("frozen" if m not in row else
                                           f"rho {row[m]['rho']} d {row[m]['delta']} dr {row[m]['delta_round']} "
                                           f"streak {row[m]['streak']}") for m in modes)
            print(f"round {r:3d} ({stats[r]['env_steps']} steps, {stats[r]['success_pairs']} success pairs): {cells}",
                  flush=True)
    events = rundata.read_jsonl(run_dir / "events.jsonl")[0]
    run_freeze = next((e.get("env_steps") for e in events if e.get("event") == "freeze"), None)
    report = {"run": {"dir": str(run_dir), "env": config.get("env"), "config": config.get("config"),
                      "stability_frames": config.get("stability_frames", "anchors"), "freeze_step": run_freeze,
                      "anchors": anchor_source},
              "seed": seed, "modes": list(modes), "until_steps": until_steps, "device": str(device),
              "rounds": rows, "frozen": frozen}
    out = pathlib.Path(out) if out is not None else run_dir / "stability_replay.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    if not quiet:
        print(f"the run froze at {run_freeze}; replayed freezes: "
              + ", ".join(f"{m} {'never' if f is None else f['env_steps']}" for m, f in frozen.items()))
        print(f"wrote {out}")
    return report


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--seed", type=int, default=0, help="the fresh ensemble's weights and shuffles")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    p.add_argument("--out", default=None, help="the JSON report (default RUN_DIR/stability_replay.json)")
    p.add_argument("--device", default="cpu", help="where the fresh ensemble trains (cpu, cuda)")
    p.add_argument("--until-steps", type=int, default=None, metavar="N",
                   help="replay only the rounds labelled at or before N env steps (default: all)")
    args = p.parse_args(argv)
    try:
        replay(args.run_dir, args.seed, args.modes, args.out, device=args.device, until_steps=args.until_steps)
    except ReplayError as e:
        print(f"stability_replay: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
