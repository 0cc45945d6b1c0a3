"""Qwen-VL grounding: the paper's prompt, tolerant reply parsing, coordinate mapping.

Qwen2.5-VL answers with boxes in the pixels of its *resized input* (``smart_resize`` to
multiples of 28), so boxes are mapped back to the original image with separate x and y
scales taken from the processor's ``image_grid_thw`` (grid in 14-px patches). Qwen3-VL
answers on a relative 0-1000 grid over the image, whatever its input size (``GRID``):
reading one convention as the other puts every box in the wrong place without an error,
so each detector class names its own.
"""

from __future__ import annotations

import base64
import io
import json
import math
import re
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
import zlib
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

import numpy as np
import torch
from PIL import Image

from gaussdet.detect.base import Detected, Detector, add_dropped, clean_boxes
from gaussdet.utils.hf import load_pretrained
from gaussdet.errors import GaussDetError

# Supplementary B, verbatim.
PROMPT = ("Detect the objects corresponding to the following description if present: '{target_str}'. "
          "Output the results as a JSON list where each item has a key 'bbox_2d' and a value being the bounding box "
          "coordinates.")


def qwen_prompt(target: str) -> str:
    return PROMPT.format(target_str=target)


_FENCE = re.compile(r"```(?:json)?\s*(.*?)```", re.S)


def parse_qwen_reply(text: str) -> tuple[list[list[float]], int]:
    """Boxes from a reply (fenced or bare JSON, a list or one object, trailing text,
    items without ``bbox_2d`` or with bad values skipped). Returns (boxes, n_bad)."""
    cands = _FENCE.findall(text) + [text]
    items = None
    for c in cands:
        c = c.strip()
        for start, end in (("[", "]"), ("{", "}")):
            i, j = c.find(start), c.rfind(end)
            if i < 0 or j <= i:
                continue
            try:
                val = json.loads(c[i : j + 1])
            except json.JSONDecodeError:
                continue
            # accept an object, or a list holding objects (not a bare coordinate list)
            if isinstance(val, dict) or (isinstance(val, list) and any(isinstance(v, dict) for v in val)):
                items = val
                break
        if items is not None:
            break
    if items is None:
        # last resort (e.g. a reply cut off mid-list): bbox_2d arrays anywhere in the text
        found = re.findall(r'"?bbox_2d"?\s*:\s*\[([^\]]*)\]', text)
        items = [{"bbox_2d": [v for v in f.split(",")]} for f in found]
    if isinstance(items, dict):
        items = [items]
    boxes, bad = [], 0
    for it in items if isinstance(items, list) else []:
        b = it.get("bbox_2d") if isinstance(it, dict) else None
        try:
            v = [float(x) for x in b]
            if len(v) != 4 or not all(math.isfinite(x) for x in v):
                raise ValueError
            boxes.append(v)
        except (TypeError, ValueError):
            bad += 1
    return boxes, bad


def smart_resize(h: int, w: int, factor: int = 28, min_pixels: int = 3136, max_pixels: int = 12845056) -> tuple[int, int]:
    """qwen-vl-utils' resize rule: sides rounded to multiples of ``factor``, area in range."""
    hb = max(factor, round(h / factor) * factor)
    wb = max(factor, round(w / factor) * factor)
    if hb * wb > max_pixels:
        beta = math.sqrt(h * w / max_pixels)
        hb = math.floor(h / beta / factor) * factor
        wb = math.floor(w / beta / factor) * factor
    elif hb * wb < min_pixels:
        beta = math.sqrt(min_pixels / (h * w))
        hb = math.ceil(h * beta / factor) * factor
        wb = math.ceil(w * beta / factor) * factor
    return hb, wb


RELATIVE_GRID = 1000  # Qwen3-VL's box coordinates: 0..1000 across the image


def map_boxes(boxes, input_hw: tuple[int, int] | None, orig_hw: tuple[int, int], grid: int | None = None) -> np.ndarray:
    """Boxes [K, 4] xyxy -> original pixels: from model-input pixels [h, w] (Qwen2.5-VL;
    separate x and y scales), or, with ``grid``, from a 0..grid relative grid (Qwen3-VL)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    if grid:
        sy, sx = orig_hw[0] / grid, orig_hw[1] / grid
    else:
        sy, sx = orig_hw[0] / input_hw[0], orig_hw[1] / input_hw[1]
    return b * [sx, sy, sx, sy]


def shuffled(prompts: list[str], image_name: str, seed: int) -> list[int]:
    """The per-image class order (paper: shuffled per image to avoid order bias)."""
    rng = np.random.default_rng([seed, zlib.crc32(image_name.encode())])
    return rng.permutation(len(prompts)).tolist()


def detections_from_replies(replies, orig_hw: tuple[int, int], grid: int | None = None) -> Detected:
    """(prompt index, reply text, model input [h, w]) per prompt of one image -> its
    detections in original pixels and the boxes dropped (unreadable or bad), by reason.
    ``grid``: the replies' boxes are on a relative 0..grid grid (Qwen3-VL)."""
    h, w = orig_hw
    boxes, labels, bad = [], [], 0
    for i, reply, input_hw in replies:
        bx, nb = parse_qwen_reply(reply)
        bad += nb
        for b in map_boxes(bx, input_hw, (h, w), grid):
            boxes.append(b)
            labels.append(i)
    d, dropped = clean_boxes(boxes, labels, None, w, h)
    return Detected(d, add_dropped(dropped, {"unreadable": bad}) if bad else dropped)


class QwenDetector(Detector):
    """Qwen2.5-VL-Instruct through transformers; one prompt per class, all boxes kept."""

    NAME, TITLE, MODEL_CLASS, DEFAULT_MODEL = "qwen", "Qwen2.5-VL", "Qwen2_5_VLForConditionalGeneration", \
        "Qwen/Qwen2.5-VL-7B-Instruct"
    GRID: int | None = None  # the boxes' convention: model-input pixels
    PATCH = 14  # pixels a patch of image_grid_thw covers

    def __init__(self, model: str | None = None, device: str | None = None,
                 max_new_tokens: int = 512, seed: int = 0, min_pixels: int | None = None,
                 max_pixels: int | None = None, model_obj=None, processor=None, **_):
        model = model or self.DEFAULT_MODEL
        super().__init__(self.NAME, {"model": str(model), "max_new_tokens": max_new_tokens, "seed": seed,
                                     "min_pixels": min_pixels, "max_pixels": max_pixels})
        self.max_new_tokens, self.seed = max_new_tokens, seed
        if model_obj is None:
            def load():
                import transformers  # optional extra

                kw = {k: v for k, v in (("min_pixels", min_pixels), ("max_pixels", max_pixels)) if v}
                return (getattr(transformers, self.MODEL_CLASS).from_pretrained(
                    model, torch_dtype="auto", device_map=device or ("auto" if torch.cuda.is_available() else None)),
                    transformers.AutoProcessor.from_pretrained(model, **kw))

            model_obj, processor = load_pretrained(self.TITLE, model, load)
        self.model, self.processor = model_obj.eval(), processor

    def generate(self, image: np.ndarray, target: str) -> tuple[str, tuple[int, int]]:
        pil = Image.fromarray(image)
        messages = [{"role": "user", "content": [{"type": "image", "image": pil},
                                                 {"type": "text", "text": qwen_prompt(target)}]}]
        text = self.processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        inputs = self.processor(text=[text], images=[pil], padding=True, return_tensors="pt").to(self.model.device)
        with torch.no_grad():
            out = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        reply = self.processor.batch_decode(out[:, inputs["input_ids"].shape[1]:], skip_special_tokens=True)[0]
        t, gh, gw = (int(x) for x in inputs["image_grid_thw"][0])
        return reply, (gh * self.PATCH, gw * self.PATCH)

    def detect(self, image, prompts, image_name=""):
        replies = []
        for i in shuffled(prompts, image_name, self.seed):
            reply, input_hw = self.generate(image, prompts[i])
            replies.append((i, reply, input_hw))
        return detections_from_replies(replies, image.shape[:2], self.GRID)


class Qwen3Detector(QwenDetector):
    """Qwen3-VL-Instruct through transformers: the paper's prompt, its boxes read on
    Qwen3-VL's relative 0-1000 grid."""

    NAME, TITLE, MODEL_CLASS, DEFAULT_MODEL = "qwen3", "Qwen3-VL", "Qwen3VLForConditionalGeneration", \
        "Qwen/Qwen3-VL-8B-Instruct"
    GRID = RELATIVE_GRID
    PATCH = 16


RETRYABLE_HTTP = {429} | set(range(500, 600))


class _Cancelled(GaussDetError):
    """A request not sent because another one failed for good."""


class QwenOpenAIDetector(Detector):
    """The same prompting against an OpenAI-compatible server (vLLM, SGLang).

    The server resizes like the HF processor; the client reproduces ``smart_resize``
    with the server's ``min_pixels``/``max_pixels`` (defaults of the Qwen2.5-VL
    processor) to map boxes back. Requests: ``concurrency`` in flight, ``timeout``
    seconds each, ``retries`` more tries with exponential backoff (0.5 s, 1 s, ...) on
    retryable errors only (connection errors, timeouts, HTTP 429 and 5xx). An invalid
    URL, another HTTP error or a reply that is not a chat completion fails at once, and
    the first failure cancels the requests not yet sent: :meth:`time_bound` holds.
    """

    NAME, DEFAULT_MODEL = "qwen-openai", "Qwen/Qwen2.5-VL-7B-Instruct"
    GRID: int | None = None  # the boxes' convention: model-input pixels (smart_resize reproduced here)

    def __init__(self, endpoint: str | None = None, model: str | None = None, api_key: str | None = None,
                 concurrency: int = 8, retries: int = 2, timeout: float = 60.0, max_new_tokens: int = 512,
                 seed: int = 0, min_pixels: int = 3136, max_pixels: int = 12845056, **_):
        model = model or self.DEFAULT_MODEL
        if not endpoint:
            raise GaussDetError(f"{self.NAME} needs --endpoint (e.g. http://localhost:8000/v1)")
        url = urllib.parse.urlparse(endpoint)
        if url.scheme not in ("http", "https") or not url.netloc:
            raise GaussDetError("not an http(s) URL (e.g. http://localhost:8000/v1)", endpoint)
        if timeout is None or not timeout > 0:
            raise GaussDetError(f"--timeout must be > 0 seconds, got {timeout}")
        if retries is None or int(retries) < 0:
            raise GaussDetError(f"--retries must be >= 0, got {retries}")
        super().__init__(self.NAME, {"endpoint": endpoint, "model": model, "max_new_tokens": max_new_tokens,
                                     "seed": seed, "min_pixels": min_pixels, "max_pixels": max_pixels})
        self.endpoint = endpoint.rstrip("/")
        if not self.endpoint.endswith("/chat/completions"):
            self.endpoint += "/chat/completions"
        self.model_name, self.api_key = model, api_key
        self.concurrency, self.retries, self.timeout = max(1, int(concurrency)), int(retries), float(timeout)
        self.max_new_tokens, self.seed = max_new_tokens, seed
        self.min_pixels, self.max_pixels = min_pixels, max_pixels
        self._failed = threading.Event()
        self.batch_size = 4 * self.concurrency  # images per detect_many call: keeps the pool full

    def request_bound(self) -> float:
        """Seconds one request can take at most: every try times out, with the backoffs."""
        return (self.retries + 1) * self.timeout + sum(0.5 * 2 ** a for a in range(self.retries))

    def time_bound(self, n_requests: int) -> float:
        """Wall-clock bound for ``n_requests`` at this concurrency."""
        return math.ceil(n_requests / self.concurrency) * self.request_bound()

    def _request(self, image_b64: str, target: str) -> str:
        try:
            return self._request_once(image_b64, target)
        except GaussDetError:
            self._failed.set()  # in the worker itself: no later request of this batch starts
            raise

    def _request_once(self, image_b64: str, target: str) -> str:
        body = json.dumps({"model": self.model_name, "temperature": 0.0, "max_tokens": self.max_new_tokens,
                           "messages": [{"role": "user", "content": [
                               {"type": "image_url", "image_url": {"url": f"data:image/png;base64,{image_b64}"}},
                               {"type": "text", "text": qwen_prompt(target)}]}]}).encode()
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        delay = 0.5
        for attempt in range(self.retries + 1):
            if self._failed.is_set():  # another request failed for good: stop early
                raise _Cancelled("cancelled after another request failed", self.endpoint)
            try:
                req = urllib.request.Request(self.endpoint, data=body, headers=headers, method="POST")
                with urllib.request.urlopen(req, timeout=self.timeout) as r:
                    raw = r.read()
            except urllib.error.HTTPError as e:
                if e.code not in RETRYABLE_HTTP:
                    raise GaussDetError(f"server refused the request (HTTP {e.code}: {e.reason})", self.endpoint) from None
                err = f"HTTP {e.code}"
            except ValueError as e:  # a URL urllib cannot use: retrying cannot help
                raise GaussDetError(f"invalid endpoint URL ({e})", self.endpoint) from None
            except (urllib.error.URLError, TimeoutError, ConnectionError, OSError) as e:
                err = f"{type(e).__name__}: {getattr(e, 'reason', e)}"
            else:
                return chat_content(raw, self.endpoint)
            if attempt < self.retries:
                time.sleep(delay)
                delay *= 2
        raise GaussDetError(f"no answer after {self.retries + 1} tries of {self.timeout:g} s ({err})", self.endpoint)

    def detect(self, image, prompts, image_name=""):
        return self.detect_many([(image, image_name)], prompts)[0]

    def detect_many(self, items: list[tuple[np.ndarray, str]], prompts: list[str]) -> list[Detected]:
        """Many images at once: all (image, prompt) requests in flight, ``concurrency`` at a time."""
        jobs = []
        for k, (img, name) in enumerate(items):
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, format="PNG")
            b64 = base64.b64encode(buf.getvalue()).decode()
            for i in shuffled(prompts, name, self.seed):
                jobs.append((k, i, b64))
        self._failed.clear()
        ex = ThreadPoolExecutor(self.concurrency)
        try:
            futures = [ex.submit(self._request, b64, prompts[i]) for _, i, b64 in jobs]
            wait(futures, return_when=FIRST_EXCEPTION)
            if any(f.done() and not f.cancelled() and f.exception() for f in futures):
                self._failed.set()
                for f in futures:
                    f.cancel()
                wait(futures)
                errors = [f.exception() for f in futures if not f.cancelled() and f.exception()]
                raise next((e for e in errors if not isinstance(e, _Cancelled)), errors[0])
            replies = [f.result() for f in futures]
        finally:
            ex.shutdown(wait=True, cancel_futures=True)
        out = []
        for k, (img, _) in enumerate(items):
            h, w = img.shape[:2]
            input_hw = None if self.GRID else smart_resize(h, w, 28, self.min_pixels, self.max_pixels)
            out.append(detections_from_replies(
                [(i, rep, input_hw) for (kk, i, _), rep in zip(jobs, replies) if kk == k], (h, w), self.GRID))
        return out


class Qwen3OpenAIDetector(QwenOpenAIDetector):
    """Qwen3-VL against an OpenAI-compatible server: its boxes on the relative 0-1000 grid."""

    NAME, DEFAULT_MODEL = "qwen3-openai", "Qwen/Qwen3-VL-8B-Instruct"
    GRID = RELATIVE_GRID


def chat_content(raw: bytes, endpoint: str) -> str:
    """The text of an OpenAI chat-completion reply; one line naming what is wrong otherwise."""
    try:
        reply = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise GaussDetError("the server's reply is not JSON", endpoint) from None
    choices = reply.get("choices") if isinstance(reply, dict) else None
    if not isinstance(choices, list) or not choices:
        raise GaussDetError("the server's reply has no 'choices' (not a chat completion)", endpoint)
    msg = choices[0].get("message") if isinstance(choices[0], dict) else None
    content = msg.get("content") if isinstance(msg, dict) else None
    if content is None:
        return ""
    if not isinstance(content, str):
        raise GaussDetError(f"the server's reply content is a {type(content).__name__}, not text", endpoint)
    return content
