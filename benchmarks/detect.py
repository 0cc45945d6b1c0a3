"""Label-map build time and the OpenAI-compatible endpoint client's throughput.

Detection speed of the tiny test models means nothing, so: (1) label-map build time per
view for 100 boxes at 1000x700 (target < 5 ms); (2) the Qwen endpoint client against a
loopback test server that answers after an artificial latency: images per second and
requests in flight for several concurrency settings.

    python benchmarks/detect.py
"""

from __future__ import annotations

import json
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import emit, machine  # noqa: E402
from gaussdet.detect import make_detector  # noqa: E402
from gaussdet.io.detections import ImageDetections  # noqa: E402
from gaussdet.labelmap import build_label_map  # noqa: E402

LATENCY = 0.2


class Handler(BaseHTTPRequestHandler):
    inflight = 0
    peak = 0
    lock = threading.Lock()

    def do_POST(self):
        self.rfile.read(int(self.headers["Content-Length"]))
        with Handler.lock:
            Handler.inflight += 1
            Handler.peak = max(Handler.peak, Handler.inflight)
        time.sleep(LATENCY)
        with Handler.lock:
            Handler.inflight -= 1
        body = json.dumps({"choices": [{"message": {"content": '```json\n[{"bbox_2d": [10, 10, 50, 60]}]\n```'}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *a):
        pass


def main() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, [1000, 700], (100, 2))
    wh = rng.uniform(10, 300, (100, 2))
    det = ImageDetections(np.concatenate([xy, xy + wh], 1).astype(np.float32), rng.integers(0, 20, 100),
                          np.ones(100, np.float32), 1000, 700)
    build_label_map(det, 1000, 700)
    times = []
    for _ in range(200):
        t = time.perf_counter()
        build_label_map(det, 1000, 700)
        times.append(time.perf_counter() - t)
    srv = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{srv.server_address[1]}/v1"
    img = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    items = [(img, f"frame_{i}") for i in range(16)]
    prompts = ["mug", "bowl", "apple"]
    client = {}
    for conc in (1, 4, 16):
        Handler.peak = 0
        d = make_detector("qwen-openai", endpoint=url, concurrency=conc)
        t = time.perf_counter()
        d.detect_many(items, prompts)
        dt = time.perf_counter() - t
        client[f"concurrency_{conc}"] = {"images_per_second": round(len(items) / dt, 2),
                                         "requests_per_second": round(len(items) * len(prompts) / dt, 2),
                                         "peak_requests_in_flight": Handler.peak}
    srv.shutdown()
    emit({"benchmark": "detect", "machine": machine(),
          "label_map_ms_per_view_100_boxes_1000x700": {"median": round(1000 * float(np.median(times)), 3),
                                                        "max": round(1000 * float(np.max(times)), 3), "target": 5},
          "endpoint_client": {"server_latency_s": LATENCY, "images": len(items), "prompts_per_image": len(prompts),
                              **client}})


if __name__ == "__main__":
    main()
