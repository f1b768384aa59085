"""Copy the small files of finished runs into a results directory that is committed (results/study/).

    python analysis/collect_runs.py runs/sweep --to results/study             # finished runs only
    python analysis/collect_runs.py runs/sweep --to results/study --dry-run   # what it would copy
    python analysis/collect_runs.py runs/sweep --to results/study --include-incomplete

Per run directory (found as make_tables.py finds them: a config.json beside metrics.jsonl or
summary.json) it copies ``config.json``, ``metrics.jsonl`` and ``summary.json`` to
``<to>/<run directory name>/``, and ``events.jsonl`` (label rounds, reward updates, the freeze) and
``labels.jsonl`` (the labelled pairs with the env's progress of each side, what the labels table
reads) gzip-compressed as ``events.jsonl.gz`` and ``labels.jsonl.gz``: what analysis/ reads
(``rundata.read_jsonl`` finds either name), a few hundred KB at most. Compressed, a run's events
take ~1/5 of the room: committed results travel with every GPU call, 64 MiB in all. Checkpoints, replay buffers, label images, the label cache and
TensorBoard files stay where they are.

A run without ``summary.json`` ``complete: true`` is left out unless ``--include-incomplete`` (it
would be copied again, whole, once it has finished). A destination that already holds a
different run (another env, config or seed under the same name) is an error; one that holds the
same run is brought up to date.
"""

from __future__ import annotations

import argparse
import gzip
import json
import pathlib
import shutil
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
sys.path.insert(1, str(pathlib.Path(__file__).resolve().parents[1] / "train"))
import rundata  # noqa: E402
from sweep import RUN_IDENTITY  # noqa: E402  (standard library only at import)

SMALL_FILES = ("config.json", "metrics.jsonl", "summary.json")
COMPRESSED_FILES = ("events.jsonl", "labels.jsonl")     # copied compressed, as NAME + ".gz"


def gz_bytes(data: bytes) -> bytes:
    """``data`` gzip-compressed with no timestamp or name in the header, so the same file always
    gives the same bytes (an unchanged run is recognised as such)."""
    return gzip.compress(data, compresslevel=9, mtime=0)


def _compressed(src: pathlib.Path, name: str) -> bytes | None:
    """The run's ``name`` compressed (from ``name``, or ``name.gz`` as a collected run keeps it),
    or None where it has neither."""
    if (src / name).exists():
        return gz_bytes((src / name).read_bytes())
    if (src / (name + ".gz")).exists():
        return (src / (name + ".gz")).read_bytes()
    return None


def _identity(config: dict | None) -> tuple:
    """What makes two run directories the same run (train/sweep.py's ``RUN_IDENTITY``): a destination
    holding the same name but other values is another run (a variant beyond the paper, another
    labeller or reward), never overwritten."""
    config = config or {}
    # a key newer than a run's config.json reads as its off value: missing, None and 0 are one
    # (the options added later, --reward-pessimism, --oracle-abstain, are off at 0 or None)
    return tuple(None if config.get(k) in (None, 0, 0.0) else config.get(k) for k in RUN_IDENTITY)


def collect(roots, to: pathlib.Path, include_incomplete: bool = False, dry_run: bool = False,
            card: str | None = None, runs_at_once: int | None = None, group_members: int | None = None,
            runs_on_card: int | None = None) -> dict:
    """Copy the small files of the runs under ``roots`` to ``to``; returns what was done. ``card``:
    the card the runs ran on, written to ``card.json`` beside those whose config.json predates
    ``device_name`` (a run that names another card is an error); ``runs_at_once``: how many runs
    shared that card, for runs whose summary.json does not count it (``card_processes``);
    ``group_members``: how many members of a train/group.py process really stepped together, for
    members whose summary.json does not count it (``group.members_stepping_mean``); ``runs_on_card``:
    how many runs shared the card in all, itself included, stated where the recorded processes
    cannot tell (processes of different sizes: a train/group.py process beside single runs), and
    read before any count of processes."""
    to = pathlib.Path(to)
    done = {"copied": [], "skipped_incomplete": [], "unchanged": []}
    to_resolved = to.resolve()
    for src in rundata.find_run_dirs(roots):
        if to_resolved == src or to_resolved in src.parents:
            continue     # already inside the results directory
        run = rundata.load_run(src)
        if not run.complete and not include_incomplete:
            done["skipped_incomplete"].append(str(src))
            continue
        dst = to / src.name
        if (dst / "config.json").exists():
            theirs = rundata.read_json(dst / "config.json")
            if _identity(theirs) != _identity(run.config):
                raise SystemExit(f"{dst} already holds another run ({_identity(theirs)}) than {src} "
                                 f"({_identity(run.config)}); rename one of them")
        files = [f for f in SMALL_FILES if (src / f).exists()]
        packed = {name + ".gz": data for name in COMPRESSED_FILES if (data := _compressed(src, name)) is not None}
        stated = {}
        if card:
            recorded = run.config.get("device_name")
            if recorded and recorded != card:
                raise SystemExit(f"{src}: --card {card!r}, but its config.json records {recorded!r}")
            if not recorded:
                stated["device_name"] = card
        if runs_at_once is not None and run.card_processes_recorded is None:
            stated["processes_max"] = int(runs_at_once)
        if (group_members is not None and run.config.get("group")
                and ((run.summary or {}).get("group") or {}).get("members_stepping_mean") is None):
            stated["group_members"] = int(group_members)
        if runs_on_card is not None:
            stated["runs_on_card"] = int(runs_on_card)
        if stated:
            stated["stated"] = ("given to collect_runs.py (--card, --runs-at-once, --group-members, --runs-on-card) "
                                "when the run was collected; the run's own files do not record it, or cannot tell it")
        else:
            stated = None
        same = all((dst / f).exists() and (dst / f).read_bytes() == (src / f).read_bytes() for f in files)
        same = same and all((dst / g).exists() and (dst / g).read_bytes() == data for g, data in packed.items())
        # a plain copy left from before the compressed ones would be read instead of them
        stale = [dst / g[:-3] for g in packed if (dst / g[:-3]).exists() and (dst / g[:-3]).resolve() != (src / g[:-3]).resolve()]
        if same and not stale and (stated is None or rundata.read_json(dst / rundata.CARD_FILE) == stated):
            done["unchanged"].append(str(dst))
            continue
        if not dry_run:
            dst.mkdir(parents=True, exist_ok=True)
            for f in files:
                shutil.copy2(src / f, dst / f)
            for g, data in packed.items():
                (dst / g).write_bytes(data)
            for f in stale:
                f.unlink()
            if stated is not None:
                (dst / rundata.CARD_FILE).write_text(json.dumps(stated, indent=1) + "\n")
        names = files + list(packed) + ([rundata.CARD_FILE] if stated else [])
        done["copied"].append(f"{src} -> {dst} ({', '.join(names)})")
    return done


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("roots", nargs="+", help="directories searched for run directories")
    p.add_argument("--to", required=True, help="the results directory (e.g. results/study)")
    p.add_argument("--include-incomplete", action="store_true", help="also copy runs that have not finished")
    p.add_argument("--dry-run", action="store_true", help="only say what would be copied")
    p.add_argument("--card", default=None,
                   help="the card the runs ran on (e.g. 'NVIDIA H100 80GB HBM3'), for runs whose config.json "
                        "predates device_name (2026-12-23): written to card.json beside them, which the "
                        "tables and figures read")
    p.add_argument("--runs-at-once", type=int, default=None,
                   help="how many runs shared the card, for runs whose summary.json does not count it "
                        "(card_processes, runs since 2026-12-24): written to card.json")
    p.add_argument("--group-members", type=int, default=None,
                   help="for members of a train/group.py process whose summary.json does not count the members "
                        "that stepped beside them (group.members_stepping_mean, runs since 2026-12-24b): how many "
                        "did, e.g. 1 when the others failed at once; written to card.json")
    p.add_argument("--runs-on-card", type=int, default=None,
                   help="how many runs shared the card in all, the run itself included, where its recorded GPU "
                        "processes cannot tell (a train/group.py process of two beside two single runs: 4, where "
                        "the processes, 3, times its group's 2 would say 6); written to card.json, read first")
    args = p.parse_args(argv)
    if args.group_members is not None and args.group_members < 1:
        p.error("--group-members counts the run itself: 1 or more")
    if args.runs_on_card is not None and args.runs_on_card < 1:
        p.error("--runs-on-card counts the run itself: 1 or more")
    done = collect(args.roots, pathlib.Path(args.to), args.include_incomplete, args.dry_run, args.card,
                   args.runs_at_once, args.group_members, args.runs_on_card)
    verb = "would copy" if args.dry_run else "copied"
    for line in done["copied"]:
        print(f"{verb} {line}")
    print(f"{len(done['copied'])} run(s) {verb}, {len(done['unchanged'])} already up to date, "
          f"{len(done['skipped_incomplete'])} not finished (left out)", file=sys.stderr)
    return done


if __name__ == "__main__":
    main()
