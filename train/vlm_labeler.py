"""The VLM labeller: a vision-language model behind an OpenAI-compatible chat-completions API
(OpenRouter by default; vLLM, Ollama, llama.cpp or any compatible server by base URL) answers
"which of these two images shows more progress towards the goal?".

:class:`VLMLabeler` implements train/labelers.py's :class:`~labelers.Labeler` interface with a
single-request prompt (RAPID, ``--prompt one``) or a two-stage prompt (RL-VLM-F, ``--prompt
two``), many requests in flight, retries with Retry-After, cost and call caps, a circuit breaker
and an on-disk label cache (:class:`LabelCache`). Its flags and factory live in labelers.py
(``add_labeler_args``, ``make_labeler``); this file is the prompts, the answer parser, the HTTP
client and the cache. The API key comes from an environment variable only.
"""

from __future__ import annotations

import base64
import concurrent.futures
import datetime
import email.utils
import hashlib
import io
import json
import logging
import os
import pathlib
import random
import re
import threading
import time
import urllib.parse

import numpy as np

import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from labelers import DEFAULT_BASE_URL, DEFAULT_MODEL, Labeler, LabelingStopped  # noqa: E402

log = logging.getLogger("labelers")

# --------------------------------------------------------------------------------------------
# VLM labeller over the OpenAI-compatible chat-completions API
# --------------------------------------------------------------------------------------------


# The prompts (our own wording). {goal} is the task's goal phrase, e.g. "open the drawer".
PROMPT_ONE = """You are judging the progress of a robot arm on a task. The goal of the task is: {goal}.

You get two camera images of the same scene, in this order: Image 1, then Image 2.
Decide which image shows the goal more fully achieved.

Answer in exactly this format:
Image 1: <one short sentence on how far the goal is achieved in Image 1>
Image 2: <one short sentence on how far the goal is achieved in Image 2>
LABEL: <0, 1 or -1>

Use LABEL: 0 if Image 1 shows the goal better achieved, LABEL: 1 if Image 2 does, and LABEL: -1 if you
cannot tell or there is no real difference. The LABEL line must be the last line."""

PROMPT_TWO_ANALYSIS = """You are looking at a robot arm working on a task. The goal of the task is: {goal}.

You get two camera images of the same scene, in this order: Image 1, then Image 2.
1. What does Image 1 show, with respect to the goal?
2. What does Image 2 show, with respect to the goal?
3. Do the two images differ in how far the goal "{goal}" is achieved? If they do, which one is further along?"""

PROMPT_TWO_LABEL = """A robot arm is working on a task whose goal is: {goal}.
Someone compared two camera images of the scene (Image 1 and Image 2) and wrote this analysis:

---
{analysis}
---

Based on the analysis, reply with one line holding a single number:
0 if Image 1 shows the goal better achieved, 1 if Image 2 does, -1 if the analysis is unsure or finds no difference."""

# "LABEL: 1", "**Label** = -1", "label 0" ... on a line of its own (markdown marks tolerated).
_LABEL_LINE = re.compile(r"^[\s*_`#>\-]*label[\s*_`]*[:=]?[\s*_`]*(-1|0|1)(?!\.?\d)[\s*_`.]*$", re.IGNORECASE | re.MULTILINE)
_BARE_LABEL = re.compile(r"^[\s*_`\"'(\[]*(-1|0|1)[\s*_`\"')\].]*$")


def parse_label(text: str | None) -> int | None:
    """The label in a VLM answer, or None when the answer cannot be read (never guessed).

    1. Every line of the form ``LABEL: <0|1|-1>`` (case, spaces, ``=`` and markdown emphasis
       tolerated); all such lines must agree, else None.
    2. Fallback: the whole answer, or else its last non-empty line, is nothing but ``0``, ``1``
       or ``-1`` (quotes, brackets, a full stop or markdown marks around it tolerated).
    Anything else is None (the caller records -1 and counts it as unparseable).
    """
    if not text:
        return None
    found = {int(m) for m in _LABEL_LINE.findall(text)}
    if found:
        return found.pop() if len(found) == 1 else None
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    for candidate in ([text.strip()] + lines[-1:]) if lines else []:
        m = _BARE_LABEL.match(candidate)
        if m:
            return int(m.group(1))
    return None


def parse_retry_after(value: str | None) -> float | None:
    """Seconds to wait from a Retry-After header (delay seconds or an HTTP date), or None."""
    if value is None:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError, IndexError):
        return None
    if when is None:
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=datetime.timezone.utc)
    return max(0.0, (when - datetime.datetime.now(datetime.timezone.utc)).total_seconds())


def image_hash(img: np.ndarray) -> str:
    """Content hash of one image (shape, dtype and pixels)."""
    a = np.ascontiguousarray(img)
    h = hashlib.sha256(f"{a.shape}|{a.dtype}|".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def png_data_url(img: np.ndarray) -> str:
    """A (H,W,3) uint8 image as a PNG ``data:`` URL."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG", compress_level=1)  # lossless; speed over a few bytes
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


class LabelCache:
    """Answers already paid for, on disk: one JSON line per comparison in ``<dir>/labels.jsonl``.

    Appends are flushed and fsynced one by one (a kill loses at most the line being written; a torn
    last line is skipped on load). Several runs may share one directory.
    """

    def __init__(self, directory):
        self.dir = pathlib.Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / "labels.jsonl"
        self._lock = threading.Lock()
        self._entries: dict[str, dict] = {}
        if self.path.exists():
            with open(self.path, encoding="utf-8") as f:
                for line in f:
                    try:
                        rec = json.loads(line)
                        self._entries[rec["key"]] = rec
                    except (ValueError, KeyError, TypeError):
                        continue  # torn or foreign line
        self._file = open(self.path, "a", encoding="utf-8")

    def __len__(self):
        return len(self._entries)

    def get(self, key: str) -> dict | None:
        with self._lock:
            return self._entries.get(key)

    def put(self, key: str, record: dict) -> None:
        rec = dict(record, key=key)
        line = json.dumps(rec, sort_keys=True) + "\n"
        with self._lock:
            self._entries[key] = rec
            self._file.write(line)
            self._file.flush()
            os.fsync(self._file.fileno())

    def close(self):
        with self._lock:
            if not self._file.closed:
                self._file.close()


class _Stop(Exception):
    """The whole run must stop (402, caps, credentials, unknown model)."""


class _Failed(Exception):
    """This comparison failed (no label), after any retries."""


class _NotDone(Exception):
    """Abandoned because the labeller is stopping."""


class VLMLabeler(Labeler):
    """Preference labels from a VLM behind an OpenAI-compatible ``/chat/completions`` endpoint.

    Each comparison is one request (``prompt="one"``) or two (``prompt="two"``: an analysis call with
    both images, then a text-only label call). Up to ``concurrency`` comparisons are in flight (one
    thread pool, one ``requests.Session``); results come back in pair order. See the module
    docstring and the README section "Labelling with a VLM" for faults, caps and the cache.
    """

    name = "vlm"

    def __init__(self, goal_phrase: str, base_url: str = DEFAULT_BASE_URL, model: str = DEFAULT_MODEL,
                 prompt: str = "one", api_key_env: str = "OPENROUTER_API_KEY", concurrency: int = 40,
                 timeout: float = 20.0, retries: int = 3, backoff: float = 1.0, max_wait: float = 60.0,
                 breaker: int = 10, max_calls: int = 0, max_cost: float = 0.0, max_tokens: int = 1024,
                 label_tokens: int = 16, temperature: float = 0.0, price_prompt: float = 0.0,
                 price_completion: float = 0.0, app_url: str | None = None, app_name: str | None = None,
                 cache_dir=None, seed: int | None = None):
        super().__init__()
        import requests  # only the VLM labeller needs it
        import requests.adapters

        self._requests_mod = requests
        if prompt not in ("one", "two"):
            raise ValueError(f"--prompt must be 'one' or 'two', got {prompt!r}")
        if not goal_phrase or not str(goal_phrase).strip():
            raise ValueError("the VLM labeller needs the task's goal phrase")
        if concurrency < 1:
            raise ValueError(f"--vlm-concurrency must be >= 1, got {concurrency}")
        if retries < 0 or timeout <= 0 or breaker < 1:
            raise ValueError("--vlm-retries must be >= 0, --vlm-timeout > 0 and --vlm-breaker >= 1")
        self.goal = str(goal_phrase).strip()
        self.base_url = base_url.rstrip("/")
        self.url = self.base_url + "/chat/completions"
        self.model, self.prompt = model, prompt
        self.concurrency, self.timeout, self.retries = int(concurrency), float(timeout), int(retries)
        self.backoff, self.max_wait, self.breaker = float(backoff), float(max_wait), int(breaker)
        self.max_calls, self.max_cost = int(max_calls or 0), float(max_cost or 0.0)
        self.max_tokens, self.label_tokens, self.temperature = int(max_tokens), int(label_tokens), float(temperature)
        self.price_prompt, self.price_completion = float(price_prompt), float(price_completion)
        self.api_key_env = api_key_env

        key = os.environ.get(api_key_env, "").strip() if api_key_env else ""
        host = urllib.parse.urlparse(self.base_url).hostname or ""
        if not key and host.endswith("openrouter.ai"):
            raise ValueError(f"no API key: set the environment variable {api_key_env} (or pick another with --api-key-env)")
        self._secret = key  # never logged, never written; only sent in the Authorization header

        self.prompts = self._prompt_texts()
        # The cache key covers model, prompt format and the exact prompt text (goal included).
        self._key_prefix = json.dumps([self.model, self.prompt, self.prompts], sort_keys=True)
        self.cache = LabelCache(cache_dir) if cache_dir is not None else None

        self._session = requests.Session()
        adapter = requests.adapters.HTTPAdapter(pool_connections=1, pool_maxsize=self.concurrency, max_retries=0)
        self._session.mount("http://", adapter)
        self._session.mount("https://", adapter)
        self._session.headers.update({"Content-Type": "application/json", "Accept": "application/json"})
        if key:
            self._session.headers["Authorization"] = f"Bearer {key}"
        if app_url:
            self._session.headers["HTTP-Referer"] = app_url
        if app_name:
            self._session.headers["X-Title"] = app_name
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=self.concurrency, thread_name_prefix="vlm")
        self._rng = random.Random(seed)
        self._stop_event = threading.Event()
        self.stop_reason: str | None = None
        self._consecutive_failures = 0
        self._counts = {"cache_hits": 0, "retries": 0, "failed": 0, "unparseable": 0,
                        "prompt_tokens": 0, "completion_tokens": 0}
        self._cost = 0.0
        self._errors: dict[str, int] = {}

    def __repr__(self):  # no secret in here
        return f"VLMLabeler(model={self.model!r}, prompt={self.prompt!r}, base_url={self.base_url!r})"

    # -- prompts -----------------------------------------------------------------------------
    def _prompt_texts(self) -> list[str]:
        if self.prompt == "one":
            return [PROMPT_ONE.format(goal=self.goal)]
        return [PROMPT_TWO_ANALYSIS.format(goal=self.goal), PROMPT_TWO_LABEL.format(goal=self.goal, analysis="{analysis}")]

    def _image_payload(self, text, url_a, url_b, max_tokens):
        return {
            "model": self.model,
            "messages": [{"role": "user", "content": [
                {"type": "text", "text": text},
                {"type": "image_url", "image_url": {"url": url_a}},
                {"type": "image_url", "image_url": {"url": url_b}},
            ]}],
            "max_tokens": max_tokens,
            "temperature": self.temperature,
        }

    def _text_payload(self, text, max_tokens):
        return {"model": self.model, "messages": [{"role": "user", "content": text}],
                "max_tokens": max_tokens, "temperature": self.temperature}

    def cache_key(self, img_a, img_b) -> str:
        h = hashlib.sha256(self._key_prefix.encode())
        h.update(image_hash(img_a).encode())
        h.update(image_hash(img_b).encode())
        return h.hexdigest()

    # -- the batch -----------------------------------------------------------------------------
    def _label(self, n, images_a, images_b, progress_a, progress_b, success_a, success_b, view_a=None, view_b=None):
        images_a, images_b = _as_images(images_a, "images_a"), _as_images(images_b, "images_b")
        labels = np.full(n, -1, np.int8)
        done = np.zeros(n, bool)
        keys = [self.cache_key(images_a[i], images_b[i]) for i in range(n)]
        todo: dict[str, list[int]] = {}  # one request per distinct comparison
        for i, k in enumerate(keys):
            rec = self.cache.get(k) if self.cache is not None else None
            if rec is not None:
                labels[i], done[i] = rec["label"], True
                with self._lock:
                    self._counts["cache_hits"] += 1
            else:
                todo.setdefault(k, []).append(i)
        with self._lock:
            self._comparisons += n
        if todo and self.stop_reason is None:
            futures = {self._pool.submit(self._compare_safe, images_a[idx[0]], images_b[idx[0]], k): idx
                       for k, idx in todo.items()}
            for fut, idx in futures.items():  # pair order
                status, label = fut.result()
                labels[idx] = label
                done[idx] = status in ("ok", "unparseable")  # a failure may be asked again after --resume
        if todo:
            log.info("VLM batch: %d comparisons, %d cached, %d answered, %d requests so far, $%.4f so far",
                     n, n - sum(len(v) for v in todo.values()), int(done.sum()), self._requests, self._cost)
        if self.stop_reason is not None and not done.all():
            raise LabelingStopped(self.stop_reason, labels, done)
        return labels

    def _compare_safe(self, img_a, img_b, key):
        """One comparison: (status, label) with status ok / unparseable / failed / not_done."""
        if self._stop_event.is_set():
            return "not_done", -1
        t0 = time.perf_counter()
        try:
            label, text = self._compare(img_a, img_b)
        except _NotDone:
            return "not_done", -1
        except _Stop as e:
            self._halt(str(e))
            return "not_done", -1
        except _Failed as e:
            self._record_failure(str(e))
            return "failed", -1
        except Exception as e:  # a bug must not lose the batch's other labels
            log.exception("VLM comparison crashed")
            self._record_failure(f"internal error: {type(e).__name__}")
            return "failed", -1
        with self._lock:
            self._latencies.append(time.perf_counter() - t0)
            self._consecutive_failures = 0
            if label is None:
                self._counts["unparseable"] += 1
        if self.cache is not None:
            self.cache.put(key, {"label": -1 if label is None else label, "unparseable": label is None,
                                 "model": self.model, "prompt": self.prompt, "answer": self._redact(text)[-2000:],
                                 "time": time.time()})
        return ("unparseable", -1) if label is None else ("ok", label)

    def _compare(self, img_a, img_b):
        url_a, url_b = png_data_url(img_a), png_data_url(img_b)
        if self.prompt == "one":
            text = self._post(self._image_payload(self.prompts[0], url_a, url_b, self.max_tokens))
            return parse_label(text), text
        analysis = self._post(self._image_payload(self.prompts[0], url_a, url_b, self.max_tokens))
        if self._stop_event.is_set():
            raise _NotDone()
        answer = self._post(self._text_payload(self.prompts[1].replace("{analysis}", analysis.strip()), self.label_tokens))
        return parse_label(answer), analysis + "\n=== label ===\n" + answer

    # -- one request, with retries --------------------------------------------------------------
    def _post(self, payload) -> str:
        requests = self._requests_mod
        error = "no attempt"
        for attempt in range(self.retries + 1):
            self._reserve_request(retry=attempt > 0)
            retry_after = None
            try:
                r = self._session.post(self.url, json=payload, timeout=self.timeout)
            except requests.Timeout:
                error = f"timeout after {self.timeout:g} s"
            except requests.ConnectionError as e:
                error = f"connection error ({type(e).__name__})"
            else:
                status = r.status_code
                if status == 200:
                    content, error, code = self._read_body(r)
                    if error is None:
                        return content
                    if code in (401, 402, 403):
                        self._fatal_status(code, error)
                elif status in (401, 402, 403, 404):
                    self._fatal_status(status, self._describe_error(r))
                elif status in (408, 429) or 500 <= status <= 599:
                    error = f"HTTP {status}: {self._describe_error(r)}"
                    retry_after = parse_retry_after(r.headers.get("Retry-After"))
                else:  # 400, 413, 422, ...: the request itself is wrong; retrying would not help
                    raise _Failed(f"HTTP {status}: {self._describe_error(r)}")
            if attempt == self.retries:
                break
            if retry_after is not None:
                delay = retry_after * (1.0 + 0.1 * self._rng.random())
            else:
                base = self.backoff * (2.0 ** attempt)
                delay = base * (0.5 + 0.5 * self._rng.random())
            delay = min(delay, self.max_wait)
            log.debug("VLM request failed (%s); retry %d in %.2f s", self._redact(error), attempt + 1, delay)
            if self._stop_event.wait(delay):
                raise _NotDone()
        raise _Failed(error)

    def _reserve_request(self, retry: bool) -> None:
        """Count one HTTP request, or stop first when a cap is reached or the run is stopping."""
        with self._lock:
            if self._stop_event.is_set():
                raise _NotDone()
            if self.max_calls and self._requests >= self.max_calls:
                raise _Stop(f"VLM call cap reached: {self._requests} requests made (--vlm-max-calls {self.max_calls}); "
                            "raise the cap and --resume to continue")
            if self.max_cost and self._cost >= self.max_cost:
                raise _Stop(f"VLM cost cap reached: ${self._cost:.4f} spent (--vlm-max-cost {self.max_cost:g}); "
                            "raise the cap and --resume to continue")
            self._requests += 1
            if retry:
                self._counts["retries"] += 1

    def _read_body(self, r):
        """(content, error, error_code) from an HTTP 200 response; errors inside the body count."""
        try:
            body = r.json()
        except ValueError:
            return None, "HTTP 200 with a body that is not JSON", None
        if not isinstance(body, dict):
            return None, "HTTP 200 with a JSON body that is not an object", None
        self._account_usage(body.get("usage"))
        err = body.get("error")
        if err:
            code = err.get("code") if isinstance(err, dict) else None
            msg = err.get("message") if isinstance(err, dict) else err
            code = int(code) if isinstance(code, int) or (isinstance(code, str) and code.isdigit()) else None
            return None, f"error in HTTP 200 body: {code} {str(msg)[:300]}", code
        choices = body.get("choices")
        if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
            return None, "HTTP 200 without choices", None
        choice = choices[0]
        if choice.get("finish_reason") == "error" or choice.get("error"):
            return None, f"generation error in HTTP 200 body: {str(choice.get('error'))[:300]}", None
        content = (choice.get("message") or {}).get("content")
        if isinstance(content, list):  # some servers return content parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str) or not content.strip():
            return None, f"HTTP 200 with empty content (finish_reason {choice.get('finish_reason')!r})", None
        return content, None, None

    def _account_usage(self, usage) -> None:
        if not isinstance(usage, dict):
            return
        pt, ct = usage.get("prompt_tokens") or 0, usage.get("completion_tokens") or 0
        cost = usage.get("cost")
        if not isinstance(cost, (int, float)):
            cost = (pt * self.price_prompt + ct * self.price_completion) / 1e6
        with self._lock:
            self._counts["prompt_tokens"] += int(pt)
            self._counts["completion_tokens"] += int(ct)
            self._cost += float(cost)

    def _describe_error(self, r) -> str:
        try:
            err = r.json().get("error")
            msg = err.get("message", err) if isinstance(err, dict) else err
        except (ValueError, AttributeError):
            msg = r.text
        return self._redact(str(msg or r.reason)[:300])

    def _fatal_status(self, status, detail):
        detail = self._redact(str(detail))
        if status == 402:
            raise _Stop(f"VLM endpoint says 402 (out of credits): {detail}. Add credits, then --resume; every label so far is stored")
        if status in (401, 403):
            raise _Stop(f"VLM endpoint refused the credentials (HTTP {status}): {detail}. "
                        f"Check the key in ${self.api_key_env} (--api-key-env picks another variable)")
        raise _Stop(f"VLM endpoint says 404 for {self.url} with model {self.model!r}: {detail}. "
                    "Check --vlm-base-url (it must end before /chat/completions, e.g. .../v1) and --vlm-model")

    def _redact(self, text: str) -> str:
        return text.replace(self._secret, "***") if self._secret else text

    # -- failures and stopping ------------------------------------------------------------------
    def _record_failure(self, error: str) -> None:
        error = self._redact(error)
        with self._lock:
            self._counts["failed"] += 1
            self._consecutive_failures += 1
            self._errors[error[:80]] = self._errors.get(error[:80], 0) + 1
            tripped = self._consecutive_failures >= self.breaker
            n = self._consecutive_failures
        log.warning("VLM comparison failed, recorded as no label: %s", error)
        if tripped:
            self._halt(f"VLM circuit breaker: {n} comparisons in a row failed (last: {error}). "
                       f"Check {self.base_url}, then --resume; every label so far is stored")

    def _halt(self, reason: str) -> None:
        reason = self._redact(reason)
        with self._lock:
            if self.stop_reason is None:
                self.stop_reason = reason
                log.error("VLM labelling stopped: %s", reason)
        self._stop_event.set()

    # -- accounting --------------------------------------------------------------------------
    def stats(self) -> dict:
        s = super().stats()
        with self._lock:
            s.update(self._counts)
            s["cost_usd"] = self._cost
            s["errors"] = dict(self._errors)
        s.update({"model": self.model, "prompt": self.prompt, "base_url": self.base_url, "stopped": self.stop_reason})
        return s

    def close(self) -> None:
        self._stop_event.set()
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._session.close()
        if self.cache is not None:
            self.cache.close()


def _as_images(images, name) -> np.ndarray:
    if hasattr(images, "detach"):  # a torch tensor from the GPU backend
        images = images.detach().cpu().numpy()
    a = np.asarray(images)
    if a.ndim != 4 or a.shape[-1] != 3 or a.dtype != np.uint8:
        raise ValueError(f"{name} must be (B,H,W,3) uint8, got shape {a.shape} dtype {a.dtype}")
    return a
