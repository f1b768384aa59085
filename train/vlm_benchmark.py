"""Offline VLM benchmark: how well, how fast and how cheaply does a labeller judge image pairs?

Three sub-commands::

    # 1. build a fixed set of image pairs from all five tasks (needs the envs and their experts)
    python train/vlm_benchmark.py build --out pairs.npz --pairs-per-task 200 --seed 0

    # 2. label them and score the labeller (a VLM over the network, or the no-network oracle)
    python train/vlm_benchmark.py run --pairs pairs.npz --labeler vlm --prompt one \
        --model google/gemma-3-12b-it --out results.json
    python train/vlm_benchmark.py run --pairs pairs.npz --labeler oracle --oracle-mistake 0.1 --out oracle.json

    # 3. the labeller's own overhead per comparison against a local, instantly answering server
    python train/vlm_benchmark.py overhead --comparisons 400 --concurrency 40 --out overhead.json

    # 4. the oracle's flip rates that match published VLM accuracies (train/labelers.py ORACLE_LIKE)
    python train/vlm_benchmark.py calibrate --pairs pairs.npz --seeds 20 --out calibration.json
    python train/vlm_benchmark.py run --pairs pairs.npz --labeler oracle --oracle-like gemma-3-12b --prompt two --out g2.json

`build` stores, per pair: both 128x128 frames, the task, its goal phrase, the privileged
progress/success of both states, the oracle label (success first, then progress) and whether the
pair is *clear* or *ambiguous* (near-equal by the oracle). Three quarters are clear, one quarter
ambiguous. `run` reports, per task and overall: accuracy on the clear pairs, share of -1 answers
(on clear and on ambiguous pairs), latency per comparison (mean, p50, p95), requests and cost per
comparison (and the API calls a VLM makes, or would make in the oracle's place, per comparison).

`calibrate` measures the noiseless oracle's shares of correct and wrong answers on the clear
pairs, solves for the flip rate that gives each :data:`labelers.ORACLE_LIKE` preset its published
accuracy per prompt format, and labels the pairs with that rate under ``--seeds`` seeds (mean,
std, range of the accuracy a run of ``run`` would report).

This file also holds :class:`LocalChatServer`, a small chat-completions server on 127.0.0.1 that
the tests and the `overhead` command use (it never calls a real VLM).
"""

from __future__ import annotations

import argparse
import base64
import http.server
import io
import json
import pathlib
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import labelers  # noqa: E402
import vlm_labeler  # noqa: E402


# --------------------------------------------------------------------------------------------
# A local chat-completions server (tests, overhead measurement)
# --------------------------------------------------------------------------------------------


@dataclass
class Reply:
    """What the local server sends back for one request."""

    status: int = 200
    body: object = None  # dict -> JSON, str/bytes -> raw
    headers: dict = field(default_factory=dict)
    delay: float = 0.0  # seconds to wait before answering


def chat_body(content, prompt_tokens: int = 100, completion_tokens: int = 10, cost: float | None = None,
              finish_reason: str = "stop") -> dict:
    """A chat-completions response body with one choice."""
    usage = {"prompt_tokens": prompt_tokens, "completion_tokens": completion_tokens,
             "total_tokens": prompt_tokens + completion_tokens}
    if cost is not None:
        usage["cost"] = cost
    return {"id": "local", "object": "chat.completion", "model": "local",
            "choices": [{"index": 0, "finish_reason": finish_reason,
                         "message": {"role": "assistant", "content": content}}],
            "usage": usage}


def request_images(body: dict) -> list[np.ndarray]:
    """The images (decoded PNG data URLs) in a chat-completions request body."""
    from PIL import Image

    out = []
    for msg in body.get("messages", []):
        content = msg.get("content")
        if isinstance(content, list):
            for part in content:
                if part.get("type") == "image_url":
                    url = part["image_url"]["url"]
                    head, data = url.split(",", 1)
                    assert head == "data:image/png;base64", head
                    out.append(np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")))
    return out


def request_text(body: dict) -> str:
    parts = []
    for msg in body.get("messages", []):
        content = msg.get("content")
        if isinstance(content, str):
            parts.append(content)
        elif isinstance(content, list):
            parts += [p.get("text", "") for p in content if p.get("type") == "text"]
    return "\n".join(parts)


def default_responder(body: dict, index: int, headers: dict) -> Reply:
    """Answers like a well-behaved VLM that always prefers image 2."""
    has_images = any(isinstance(m.get("content"), list) for m in body.get("messages", []))
    text = request_text(body)
    if not has_images:
        return Reply(body=chat_body("1", completion_tokens=1))  # two-stage label call
    if "LABEL:" in text:
        return Reply(body=chat_body("Image 1: not yet.\nImage 2: further along.\nLABEL: 1"))
    return Reply(body=chat_body("1. Image 1 shows little progress. 2. Image 2 shows more. 3. Image 2 is further along."))


class LocalChatServer:
    """``POST /v1/chat/completions`` on 127.0.0.1, answered by ``responder(body, index, headers) -> Reply``.

    Records every request (``record=True``) and the largest number of requests in flight at once.
    Use as a context manager; ``base_url`` is what a labeller needs.
    """

    def __init__(self, responder=default_responder, record: bool = True):
        self.responder = responder
        self.record = record
        self.requests: list[dict] = []  # {"time", "body", "headers"}
        self.in_flight = 0
        self.max_in_flight = 0
        self._lock = threading.Lock()
        self._count = 0
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"  # keep-alive, so the client's connection pool is used
            disable_nagle_algorithm = True  # no 40 ms delayed-ACK stalls between header and body writes

            def log_message(self, *a):  # quiet
                pass

            def do_POST(self):
                length = int(self.headers.get("Content-Length", 0))
                raw = self.rfile.read(length)
                with server._lock:
                    index = server._count
                    server._count += 1
                    server.in_flight += 1
                    server.max_in_flight = max(server.max_in_flight, server.in_flight)
                try:
                    try:
                        body = json.loads(raw)
                    except ValueError:
                        body = None
                    headers = dict(self.headers.items())
                    if server.record:
                        with server._lock:
                            server.requests.append({"time": time.time(), "body": body, "headers": headers, "path": self.path})
                    if not self.path.endswith("/chat/completions"):
                        reply = Reply(404, {"error": {"code": 404, "message": "not found"}})
                    else:
                        try:
                            reply = server.responder(body, index, headers)
                        except Exception as e:  # a broken responder is a 500, not a dropped connection
                            reply = Reply(500, {"error": {"code": 500, "message": f"responder failed: {type(e).__name__}"}})
                    if reply.delay:
                        time.sleep(reply.delay)
                    payload = reply.body
                    if isinstance(payload, (dict, list)):
                        payload = json.dumps(payload).encode()
                    elif isinstance(payload, str):
                        payload = payload.encode()
                    elif payload is None:
                        payload = b""
                    self.send_response(reply.status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    for k, v in reply.headers.items():
                        self.send_header(k, v)
                    self.end_headers()
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (a timeout test)
                finally:
                    with server._lock:
                        server.in_flight -= 1

        self._httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = True
        self._httpd.block_on_close = False
        self._thread = threading.Thread(target=self._httpd.serve_forever, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self._httpd.server_address[1]}/v1"

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._httpd.shutdown()
        self._httpd.server_close()


# --------------------------------------------------------------------------------------------
# build: image pairs from scripted-expert, perturbed and random rollouts
# --------------------------------------------------------------------------------------------

ALL_TASKS = ("FrankaOpenDrawer-v0", "FrankaOpenWindow-v0", "FrankaPushButton-v0", "FrankaSoccer-v0", "FrankaSweepInto-v0")
# How each env of a rollout acts: the expert, the expert with Gaussian action noise of two sizes,
# or uniform random actions; env i uses ROLLOUT_KINDS[i % 4].
ROLLOUT_KINDS = ("expert", "noisy0.3", "noisy1.0", "random")


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def oracle_label(pa, pb, sa, sb) -> np.ndarray:
    """The privileged oracle's strict answer: success first, then progress; -1 on an exact tie."""
    pa, pb, sa, sb = map(np.asarray, (pa, pb, sa, sb))
    lab = np.where(sa != sb, sb.astype(np.int8), np.where(pb > pa, 1, np.where(pa > pb, 0, -1)))
    return lab.astype(np.int8)


def collect_frames(task: str, num_envs: int, episodes: int, frame_every: int, seed: int, scene: dict | None = None,
                   kinds: tuple[str, ...] = ROLLOUT_KINDS):
    """Roll out the mixed policies and keep every ``frame_every``-th frame with its progress/success
    and its view (the env's ``visible_state()``, columns ``labelers.VIEW_KEYS``). ``scene``: the
    env's scene options (train/sac.py ``SCENE_DEFAULTS``' keys; None: the env's defaults).
    ``kinds``: the rollout kinds env i cycles through (``ROLLOUT_KINDS``' names: ``expert``,
    ``noisyW`` for the expert plus Gaussian noise of std W, ``random``)."""
    bad = [k for k in kinds if k not in ("expert", "random") and not (k.startswith("noisy") and _is_float(k[5:]))]
    if bad or not kinds:
        raise ValueError(f"unknown rollout kinds {bad or kinds}: use expert, noisyW (W a number) or random")
    import gymnasium

    import franka_pref_envs  # noqa: F401  (registers the ids)
    from franka_pref_envs.experts import expert_action

    rng = np.random.default_rng(seed)
    env = gymnasium.make_vec(task, num_envs=num_envs, render_mode="rgb_array", **(scene or {}))
    goal = env.unwrapped.goal_phrase
    steps = int(env.unwrapped.max_episode_steps)
    frames, progress, success, views = [], [], [], []
    kinds = [kinds[i % len(kinds)] for i in range(num_envs)]
    noise = np.array([float(k[5:]) if k.startswith("noisy") else 0.0 for k in kinds])[:, None]
    is_random = np.array([k == "random" for k in kinds])
    try:
        for ep in range(episodes):
            _, info = env.reset(seed=seed * 1000 + ep)
            for t in range(steps):
                act = expert_action(env)
                act = act + noise * rng.standard_normal(act.shape)
                act[is_random] = rng.uniform(-1, 1, (int(is_random.sum()), act.shape[1]))
                _, _, _, _, info = env.step(np.clip(act, -1, 1).astype(np.float32))
                if t % frame_every == frame_every - 1:
                    frames.append(np.array(env.unwrapped.render_batch()))
                    progress.append(np.asarray(info["progress"], np.float64).copy())
                    success.append(np.asarray(info["success"], bool).copy())
                    v = env.unwrapped.visible_state()
                    views.append(np.stack([np.asarray(v[k], np.float64) for k in labelers.VIEW_KEYS], 1))
    finally:
        env.close()
    return (np.concatenate(frames), np.concatenate(progress), np.concatenate(success), goal, np.concatenate(views))


def sample_pairs(progress, success, n_pairs: int, rng, clear_margin: float = 0.2, ambiguous_margin: float = 0.03,
                 frames=None, max_tries: int = 200000):
    """Indices (i, j) and a clear mask: 3/4 clear pairs (success differs, or progress differs by at
    least ``clear_margin``), 1/4 ambiguous (same success, progress within ``ambiguous_margin``)."""
    n = len(progress)
    n_clear = int(round(0.75 * n_pairs))
    want = {True: n_clear, False: n_pairs - n_clear}
    got = {True: [], False: []}
    seen = set()
    order = np.argsort(progress, kind="stable")
    rank = np.empty(n, int)
    rank[order] = np.arange(n)
    for _ in range(max_tries):
        if all(len(got[k]) >= want[k] for k in got):
            break
        need_ambiguous = len(got[False]) < want[False] and (len(got[True]) >= want[True] or rng.random() < 0.5)
        i = int(rng.integers(n))
        if need_ambiguous:  # a near neighbour in progress
            r = rank[i] + int(rng.integers(-8, 9))
            if r < 0 or r >= n:
                continue
            j = int(order[r])
        else:
            j = int(rng.integers(n))
        if i == j or (i, j) in seen or (j, i) in seen:
            continue
        if frames is not None and np.array_equal(frames[i], frames[j]):
            continue
        d = abs(progress[i] - progress[j])
        clear = bool(success[i] != success[j] or d >= clear_margin)
        ambiguous = bool(success[i] == success[j] and d <= ambiguous_margin)
        kind = True if clear else (False if ambiguous else None)
        if kind is None or len(got[kind]) >= want[kind]:
            continue
        if rng.random() < 0.5:
            i, j = j, i
        seen.add((i, j))
        got[kind].append((i, j))
    if any(len(got[k]) < want[k] for k in got):
        raise RuntimeError(f"could only find {len(got[True])} clear and {len(got[False])} ambiguous pairs "
                           f"(wanted {want[True]} and {want[False]}): collect more frames (--episodes)")
    idx = np.array(got[True] + got[False], dtype=np.int64).reshape(-1, 2)
    clear = np.array([True] * want[True] + [False] * want[False])
    perm = rng.permutation(len(idx))
    return idx[perm], clear[perm]


def cmd_build(args) -> dict:
    rng = np.random.default_rng(args.seed)
    scene = None
    if getattr(args, "scene", "default") == "presets":
        import rapid_config
        scene = rapid_config.preset_scene()
    parts = {k: [] for k in ("images_a", "images_b", "progress_a", "progress_b", "success_a", "success_b",
                             "view_a", "view_b", "oracle_label", "clear", "task", "goal")}
    for t, task in enumerate(args.tasks):
        t0 = time.perf_counter()
        frames, prog, succ, goal, view = collect_frames(task, args.num_envs, args.episodes, args.frame_every,
                                                        args.seed + 17 * t, scene=scene)
        idx, clear = sample_pairs(prog, succ, args.pairs_per_task, rng, args.clear_margin, args.ambiguous_margin, frames)
        i, j = idx[:, 0], idx[:, 1]
        parts["images_a"].append(frames[i])
        parts["images_b"].append(frames[j])
        parts["progress_a"].append(prog[i])
        parts["progress_b"].append(prog[j])
        parts["success_a"].append(succ[i])
        parts["success_b"].append(succ[j])
        parts["view_a"].append(view[i])
        parts["view_b"].append(view[j])
        parts["oracle_label"].append(oracle_label(prog[i], prog[j], succ[i], succ[j]))
        parts["clear"].append(clear)
        parts["task"].append(np.array([task] * len(idx)))
        parts["goal"].append(np.array([goal] * len(idx)))
        print(f"{task}: {len(frames)} frames (success {succ.mean():.0%}, progress mean {prog.mean():.2f}), "
              f"{len(idx)} pairs ({clear.sum()} clear) in {time.perf_counter() - t0:.1f} s", flush=True)
    data = {k: np.concatenate(v) for k, v in parts.items()}
    meta = {"seed": args.seed, "tasks": list(args.tasks), "pairs_per_task": args.pairs_per_task,
            "num_envs": args.num_envs, "episodes": args.episodes, "frame_every": args.frame_every,
            "clear_margin": args.clear_margin, "ambiguous_margin": args.ambiguous_margin,
            "rollout_kinds": list(ROLLOUT_KINDS), "scene": getattr(args, "scene", "default")}
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, meta=np.array(json.dumps(meta)), **data)
    print(f"wrote {len(data['clear'])} pairs to {out}")
    return meta


def pair_views(data: dict, rows) -> tuple:
    """``view_a``, ``view_b`` of the labeller (the oracle's visible rule) for ``rows`` of a pairs
    file; (None, None) for a file built before they were stored."""
    if "view_a" not in data:
        return None, None
    return tuple({k: data[f"view_{side}"][rows][:, c] for c, k in enumerate(labelers.VIEW_KEYS)} for side in "ab")


def load_pairs(path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data["meta"] = json.loads(str(data["meta"])) if "meta" in data else {}
    return data


# --------------------------------------------------------------------------------------------
# run: label the pairs, score the labeller
# --------------------------------------------------------------------------------------------


def score(pred, truth, clear, stats: dict, latencies) -> dict:
    """The benchmark's numbers for one set of pairs."""
    pred, truth, clear = np.asarray(pred), np.asarray(truth), np.asarray(clear, bool)
    n, nc = len(pred), int(clear.sum())
    answered_clear = clear & (pred >= 0)
    comparisons = max(stats.get("comparisons", n), 1)
    lat = np.asarray(latencies, float)
    return {
        "pairs": n,
        "clear_pairs": nc,
        "ambiguous_pairs": n - nc,
        "accuracy_clear": float(np.mean(pred[clear] == truth[clear])) if nc else None,
        "accuracy_clear_answered": float(np.mean(pred[answered_clear] == truth[answered_clear])) if answered_clear.any() else None,
        "no_preference_share": float(np.mean(pred < 0)) if n else None,
        "no_preference_share_clear": float(np.mean(pred[clear] < 0)) if nc else None,
        "no_preference_share_ambiguous": float(np.mean(pred[~clear] < 0)) if n - nc else None,
        "unparseable": stats.get("unparseable", 0),
        "failed": stats.get("failed", 0),
        "latency_mean_s": float(lat.mean()) if lat.size else None,
        "latency_p50_s": float(np.percentile(lat, 50)) if lat.size else None,
        "latency_p95_s": float(np.percentile(lat, 95)) if lat.size else None,
        "requests": stats.get("requests", 0),
        "requests_per_comparison": stats.get("requests", 0) / comparisons,
        "vlm_calls": stats.get("vlm_calls", stats.get("requests", 0)),
        "vlm_calls_per_comparison": stats.get("vlm_calls", stats.get("requests", 0)) / comparisons,
        "cost_usd": stats.get("cost_usd", 0.0),
        "cost_per_comparison_usd": stats.get("cost_usd", 0.0) / comparisons,
        "prompt_tokens": stats.get("prompt_tokens", 0),
        "completion_tokens": stats.get("completion_tokens", 0),
    }


def cmd_run(args) -> dict:
    data = load_pairs(args.pairs)
    n = len(data["clear"])
    sel = np.arange(n) if not args.limit else np.arange(min(args.limit, n))
    tasks = [t for t in dict.fromkeys(data["task"][sel].tolist())]
    pred = np.full(n, -1, np.int8)
    per_task, all_lat, totals, stopped = {}, [], {}, None
    t_start = time.perf_counter()
    for t, task in enumerate(tasks):
        idx = sel[data["task"][sel] == task]
        goal = str(data["goal"][idx[0]])
        # each task its own random stream (a noisy oracle must not flip the same positions in every task)
        lab = labelers.make_labeler(argparse.Namespace(**{**vars(args), "seed": task_seed(args.seed, t)}), goal, None)
        t0 = time.perf_counter()
        try:
            for s in range(0, len(idx), args.batch):
                b = idx[s:s + args.batch]
                pred[b] = lab.label(data["images_a"][b], data["images_b"][b], data["progress_a"][b], data["progress_b"][b],
                                    data["success_a"][b], data["success_b"][b], *pair_views(data, b))
        except labelers.LabelingStopped as e:
            pred[b] = e.labels
            stopped = e.reason
        st, lat = lab.stats(), lab.latencies
        lab.close()
        per_task[task] = score(pred[idx], data["oracle_label"][idx], data["clear"][idx], st, lat)
        per_task[task]["goal"] = goal
        per_task[task]["wall_s"] = time.perf_counter() - t0
        all_lat += lat
        for k in ("comparisons", "requests", "vlm_calls", "unparseable", "failed", "cost_usd", "prompt_tokens",
                  "completion_tokens"):
            totals[k] = totals.get(k, 0) + st.get(k, 0)
        print(f"{task}: accuracy on clear pairs {_fmt(per_task[task]['accuracy_clear'])}, "
              f"-1 share {_fmt(per_task[task]['no_preference_share'])}, "
              f"p50 latency {_fmt(per_task[task]['latency_p50_s'], 's')}", flush=True)
        if stopped:
            print(f"stopped: {stopped}", file=sys.stderr)
            break
    overall = score(pred[sel], data["oracle_label"][sel], data["clear"][sel], totals, all_lat)
    overall["wall_s"] = time.perf_counter() - t_start
    config = {k: v for k, v in sorted(vars(args).items()) if k not in ("func",)}
    result = {"config": config, "pairs_meta": data["meta"], "overall": overall, "per_task": per_task,
              "stopped": stopped}
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(f"overall: accuracy on clear pairs {_fmt(overall['accuracy_clear'])}, -1 share {_fmt(overall['no_preference_share'])}, "
          f"{overall['requests_per_comparison']:.2f} requests and ${overall['cost_per_comparison_usd']:.5f} per comparison; wrote {out}")
    return result


def task_seed(seed: int, task_index: int) -> int:
    """The labeller seed of the ``task_index``-th task of a benchmark run with ``--seed seed``."""
    return int(seed) * 1000 + int(task_index)


# --------------------------------------------------------------------------------------------
# calibrate: the oracle's flip rate that matches a published accuracy
# --------------------------------------------------------------------------------------------


def oracle_shares(data: dict, args) -> dict:
    """Shares of the clear pairs that the oracle answers correctly, wrongly and with -1, at
    mistake 0 (the other --oracle-* flags of ``args`` apply)."""
    clear = np.asarray(data["clear"], bool)
    ns = argparse.Namespace(**{**vars(args), "oracle_like": None, "oracle_mistake": 0.0, "labeler": "oracle"})
    lab = labelers.make_labeler(ns, "calibration", None)
    pred = lab.label(data["images_a"], data["images_b"], data["progress_a"], data["progress_b"],
                     data["success_a"], data["success_b"], *pair_views(data, slice(None)))
    truth = data["oracle_label"]
    nc = int(clear.sum())
    if not nc:
        raise SystemExit("calibrate: the pairs file has no clear pairs")
    return {"clear_pairs": nc, "correct": float(np.mean(pred[clear] == truth[clear])),
            "wrong": float(np.mean((pred[clear] >= 0) & (pred[clear] != truth[clear]))),
            "no_preference": float(np.mean(pred[clear] < 0))}


def realised_accuracy(data: dict, mistake: float, seeds, args) -> list[float]:
    """Clear-pair accuracy of the oracle with flip rate ``mistake``, one value per seed, labelled
    exactly as ``run`` labels them (per task, with :func:`task_seed`)."""
    clear = np.asarray(data["clear"], bool)
    tasks = list(dict.fromkeys(data["task"].tolist()))
    out = []
    for seed in seeds:
        pred = np.full(len(clear), -1, np.int8)
        for t, task in enumerate(tasks):
            idx = np.flatnonzero(data["task"] == task)
            ns = argparse.Namespace(**{**vars(args), "oracle_like": None, "oracle_mistake": mistake, "labeler": "oracle",
                                       "seed": task_seed(seed, t)})
            lab = labelers.make_labeler(ns, "calibration", None)
            for s in range(0, len(idx), args.batch):
                b = idx[s:s + args.batch]
                pred[b] = lab.label(data["images_a"][b], data["images_b"][b], data["progress_a"][b], data["progress_b"][b],
                                    data["success_a"][b], data["success_b"][b], *pair_views(data, b))
        out.append(float(np.mean(pred[clear] == data["oracle_label"][clear])))
    return out


def cmd_calibrate(args) -> dict:
    data = load_pairs(args.pairs)
    shares = oracle_shares(data, args)
    print(f"noiseless oracle on {shares['clear_pairs']} clear pairs: correct {shares['correct']:.4f}, "
          f"wrong {shares['wrong']:.4f}, -1 {shares['no_preference']:.4f}")
    presets = args.presets or sorted(labelers.ORACLE_LIKE)
    seeds = list(range(args.seeds))
    result = {"pairs": str(args.pairs), "pairs_meta": data["meta"], "oracle_at_mistake_0": shares, "seeds": seeds,
              "presets": {}, "mismatch": []}
    for name in presets:
        preset = labelers.ORACLE_LIKE[name]
        rows = {}
        for prompt, target in preset["accuracy"].items():
            try:
                rate = labelers.mistake_rate_for(target, shares["correct"], shares["wrong"])
            except ValueError as e:      # e.g. an oracle that abstains on more clear pairs than the target allows
                rate, why = None, str(e)
            stored = preset["mistake"][prompt]
            acc = realised_accuracy(data, stored, seeds, args) if seeds else []
            rows[prompt] = {"published_accuracy": target, "mistake_solved": rate, "mistake_in_table": stored,
                            "expected_accuracy_with_table_rate": shares["correct"] * (1 - stored) + shares["wrong"] * stored,
                            "accuracy_per_seed": acc,
                            "accuracy_mean": float(np.mean(acc)) if acc else None,
                            "accuracy_std": float(np.std(acc, ddof=1)) if len(acc) > 1 else None}
            if rate is None:
                result["mismatch"].append(f"{name} / {prompt}: no flip rate reaches {target:.1%} ({why})")
            elif abs(rate - stored) > args.tolerance:
                result["mismatch"].append(f"{name} / {prompt}: solved {rate:.4f}, table {stored:.4f}")
            spread = (f", over seeds {seeds[0]}..{seeds[-1]}: {rows[prompt]['accuracy_mean']:.1%} ± "
                      f"{rows[prompt]['accuracy_std'] or 0:.1%} (min {min(acc):.1%}, max {max(acc):.1%})") if acc else ""
            solved = "unreachable" if rate is None else f"{rate:.4f}"
            print(f"{name} prompt {prompt}: published {target:.1%} -> mistake {solved} (table {stored:.4f}){spread}")
        result["presets"][name] = rows
    if result["mismatch"]:
        print("the ORACLE_LIKE table in train/labelers.py differs from the solved rates: " + "; ".join(result["mismatch"]),
              file=sys.stderr)
    if args.out:
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
    result["stopped"] = "mismatch" if (result["mismatch"] and args.check) else None
    return result


def _fmt(v, unit=""):
    if v is None:
        return "n/a"
    return f"{v:.3f}{unit}" if unit else f"{v:.1%}"


# --------------------------------------------------------------------------------------------
# overhead: the labeller's own cost per comparison against a local server that answers at once
# --------------------------------------------------------------------------------------------


def synthetic_frames(n: int, seed: int = 0, size: int = 128) -> np.ndarray:
    """Smooth scene-like frames (gradient background, a few boxes) that compress like renders."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    out = np.empty((n, size, size, 3), np.uint8)
    for k in range(n):
        img = np.stack([(xx * 0.5 + 60), (yy * 0.6 + 50), np.full_like(xx, 90)], -1).astype(np.float64)
        for _ in range(4):
            x0, y0 = rng.integers(0, size - 20, 2)
            w, h = rng.integers(8, 40, 2)
            img[y0:y0 + h, x0:x0 + w] = rng.integers(0, 256, 3)
        out[k] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def cmd_overhead(args) -> dict:
    if args.pairs:
        data = load_pairs(args.pairs)
        m = min(args.comparisons, len(data["clear"]))
        a, b = data["images_a"][:m], data["images_b"][:m]
    else:
        frames = synthetic_frames(2 * args.comparisons, args.seed)
        a, b = frames[0::2], frames[1::2]
    n = len(a)
    t0 = time.perf_counter()
    for k in range(n):
        vlm_labeler.png_data_url(a[k])
        vlm_labeler.png_data_url(b[k])
    png_s = (time.perf_counter() - t0) / n
    results = {"comparisons": n, "image_shape": list(a.shape[1:]), "png_encode_per_comparison_s": png_s, "runs": []}
    with LocalChatServer(default_responder, record=False) as srv:
        for prompt in args.prompts:
            for conc in args.concurrency:
                lab = vlm_labeler.VLMLabeler("open the drawer", base_url=srv.base_url, prompt=prompt, api_key_env="",
                                          concurrency=conc, cache_dir=None)
                try:
                    label_all = lambda: lab.label(a, b, np.zeros(n), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool))  # noqa: E731
                    label_all() if args.warmup else None
                    lab._latencies.clear()
                    t0 = time.perf_counter()
                    label_all()
                    wall = time.perf_counter() - t0
                    lat = np.asarray(lab.latencies)
                finally:
                    lab.close()
                row = {"prompt": prompt, "concurrency": conc, "wall_s": wall,
                       "wall_per_comparison_s": wall / n, "comparisons_per_s": n / wall,
                       "latency_mean_s": float(lat.mean()), "latency_p50_s": float(np.percentile(lat, 50)),
                       "latency_p95_s": float(np.percentile(lat, 95))}
                results["runs"].append(row)
                print(f"prompt {prompt}, concurrency {conc:3d}: {1000 * wall / n:.2f} ms wall per comparison "
                      f"({n / wall:.0f}/s), latency p50 {1000 * row['latency_p50_s']:.2f} ms, "
                      f"p95 {1000 * row['latency_p95_s']:.2f} ms", flush=True)
    print(f"PNG encoding alone: {1000 * png_s:.2f} ms per comparison (two images)")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    return results


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("build", help="build the image pairs from env rollouts")
    b.add_argument("--out", required=True, help="output .npz file")
    b.add_argument("--pairs-per-task", type=int, default=200)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--tasks", nargs="+", default=list(ALL_TASKS))
    b.add_argument("--num-envs", type=int, default=8, help="envs per rollout batch (env i acts as ROLLOUT_KINDS[i %% 4])")
    b.add_argument("--episodes", type=int, default=4, help="rollout batches per task")
    b.add_argument("--frame-every", type=int, default=4, help="keep every k-th frame")
    b.add_argument("--clear-margin", type=float, default=0.2, help="clear: success differs or progress differs by >= this")
    b.add_argument("--ambiguous-margin", type=float, default=0.03, help="ambiguous: same success, progress within this")
    b.add_argument("--scene", choices=["default", "presets"], default="default",
                   help="the frames' scene: the env's defaults (robot drawn, objects random) or the presets' "
                        "(robot hidden, gripper marker, one object pose: what a study run's labeller sees)")
    b.set_defaults(func=cmd_build)

    r = sub.add_parser("run", help="label the pairs and score the labeller")
    r.add_argument("--pairs", required=True)
    r.add_argument("--out", required=True, help="results JSON")
    r.add_argument("--batch", type=int, default=200, help="pairs per label() call")
    r.add_argument("--limit", type=int, default=0, help="only the first N pairs (0 = all)")
    r.add_argument("--seed", type=int, default=0)
    labelers.add_labeler_args(r)
    # the benchmark scores labellers against the privileged oracle's answers, and its published
    # rows are the progress rule's; --oracle-rule visible needs a pairs file built with the views
    r.set_defaults(label_cache=None, oracle_rule="progress")
    # short aliases of the labeller flags named in the issue
    r.add_argument("--model", dest="vlm_model", default=argparse.SUPPRESS, help="alias of --vlm-model")
    r.add_argument("--base-url", dest="vlm_base_url", default=argparse.SUPPRESS, help="alias of --vlm-base-url")
    r.add_argument("--concurrency", dest="vlm_concurrency", type=int, default=argparse.SUPPRESS, help="alias of --vlm-concurrency")
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("calibrate", help="the oracle's flip rates that give the ORACLE_LIKE presets their published accuracy")
    c.add_argument("--pairs", required=True)
    c.add_argument("--presets", nargs="+", choices=sorted(labelers.ORACLE_LIKE), default=None,
                   help="presets to calibrate (default: all)")
    c.add_argument("--seeds", type=int, default=20, help="label the pairs under seeds 0..N-1 with each preset's rate")
    c.add_argument("--batch", type=int, default=200, help="pairs per label() call (as in run)")
    c.add_argument("--tolerance", type=float, default=5e-4, help="largest |solved - table| rate that counts as equal")
    c.add_argument("--check", action="store_true", help="exit with status 2 when the table differs from the solved rates")
    c.add_argument("--out", default=None, help="calibration JSON")
    c.add_argument("--seed", type=int, default=0)
    labelers.add_labeler_args(c)
    c.set_defaults(func=cmd_calibrate, oracle_rule="progress")

    o = sub.add_parser("overhead", help="time the labeller against a local server that answers at once")
    o.add_argument("--comparisons", type=int, default=400)
    o.add_argument("--concurrency", type=int, nargs="+", default=[1, 40])
    o.add_argument("--prompts", nargs="+", choices=["one", "two"], default=["one", "two"])
    o.add_argument("--pairs", default=None, help="use the frames of a pairs file (default: synthetic frames)")
    o.add_argument("--seed", type=int, default=0)
    o.add_argument("--no-warmup", dest="warmup", action="store_false")
    o.add_argument("--out", default=None)
    o.set_defaults(func=cmd_overhead)
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    result = args.func(args)
    if isinstance(result, dict) and result.get("stopped"):
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
