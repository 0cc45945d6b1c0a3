"""The interactive viewer: type a query, see the Gaussians it selects.

Built on viser (the optional extra ``gaussdet[viewer]``). The scene's Gaussians are
sent once as splats (subsampled above ``max_splats``, said on screen); a query recolours
them in place: selected Gaussians tinted, the others dimmed. In-vocabulary queries need
no recomputation; a new prompt runs the run's detector for that prompt only, or the page
says that no detector is configured.
"""

from __future__ import annotations

import io
import socket
import time
from pathlib import Path

import matplotlib
import numpy as np
import torch
from PIL import Image

from gaussdet.errors import GaussDetError
from gaussdet.io.cameras import Camera, intrinsics
from gaussdet.pipeline import Pipeline, overlay
from gaussdet.render._project import quat_to_rotmat
from gaussdet.render.view import render_view, to_uint8
from gaussdet.synth.shapes import rotmat_to_quat
from gaussdet.utils.atomic import save_png
from gaussdet.utils.log import Messages

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the file backend)

HIGHLIGHT = np.array([1.0, 0.15, 0.1])


def port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
            return True
        except OSError:
            return False


def quat_rotmats(quats: np.ndarray) -> np.ndarray:
    """[N, 4] wxyz -> [N, 3, 3] rotation matrices (numpy twin of render._project.quat_to_rotmat)."""
    return quat_to_rotmat(torch.as_tensor(np.asarray(quats, np.float64))).numpy()


def covariances(scales: np.ndarray, quats: np.ndarray) -> np.ndarray:
    """[N, 3] linear scales, [N, 4] wxyz -> [N, 3, 3] covariances."""
    R = quat_rotmats(quats)
    M = R * scales[:, None, :]
    return M @ M.transpose(0, 2, 1)


def rotmat_wxyz(R: np.ndarray) -> np.ndarray:
    return rotmat_to_quat(R[None])[0]


class GaussDetViewer:
    def __init__(self, out: str | Path, host: str = "127.0.0.1", port: int = 8080, max_splats: int = 1_000_000,
                 log=None, device: str | None = None):
        try:
            import viser
        except ImportError:
            raise GaussDetError("the viewer needs viser: pip install 'gaussdet[viewer]'") from None
        self.msg = Messages(log)
        self.log = self.msg.info
        t0 = time.perf_counter()
        self.pipe = Pipeline.open(out, log=self._status_log, device=device)
        self.out = Path(out)
        if not port_free(host, port):
            raise GaussDetError(f"port {port} on {host} is in use (give another with --port)")
        self.scene = self.pipe.scene
        self.labels_ = list(self.pipe.config.labels)
        g = self.scene.gaussians
        n = len(g)
        self.index = np.arange(n)
        if n > max_splats:
            self.index = np.sort(np.random.default_rng(0).choice(n, max_splats, replace=False))
        self.base_rgb = g.rgb_dc[self.index]
        self.base_op = g.opacities[self.index][:, None]
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.splats = self.server.scene.add_gaussian_splats(
            "/scene", centers=g.means[self.index], covariances=covariances(g.scales[self.index], g.quats[self.index]),
            rgbs=self.base_rgb, opacities=self.base_op)
        for c in self.scene.cameras:
            c2w = np.linalg.inv(c.viewmat)
            fr = self.server.scene.add_camera_frustum(
                f"/cameras/{c.name}", fov=float(2 * np.arctan(c.height / 2 / c.K[1, 1])), aspect=c.width / c.height,
                scale=0.015 * self._extent(), color=(120, 120, 120), wxyz=rotmat_wxyz(c2w[:3, :3]),
                position=c2w[:3, 3])
            fr.on_click(lambda ev, cam=c: self.jump_to(cam, ev.client))
        self.result = None
        self.history: list[str] = []
        self._build_gui(n)
        self.server.on_client_connect(lambda client: self.jump_to(self.scene.cameras[0], client))
        self.load_seconds = time.perf_counter() - t0

    def _extent(self) -> float:
        m = self.scene.gaussians.means
        return float(np.percentile(np.linalg.norm(m - np.median(m, 0), axis=1), 90))

    def _status_log(self, msg: str) -> None:
        self.log(msg)
        if hasattr(self, "status"):
            self.status.content = msg

    # -- GUI -------------------------------------------------------------------------------
    def _build_gui(self, n: int) -> None:
        gui = self.server.gui
        shown = len(self.index)
        gui.add_markdown(f"**GaussDet** · {n:,} Gaussians" + (f" · showing {shown:,} (subsampled for the browser)"
                                                              if shown < n else ""))
        self.query_box = gui.add_text("Query", "")
        self.ask = gui.add_button("Ask")
        self.labels = gui.add_dropdown("Labels / earlier", ["(pick)"] + self.labels_)
        self.threshold = gui.add_slider("Threshold", 0.0, 1.0, 0.01, self.pipe.config.query.select_threshold)
        self.status = gui.add_markdown("Type a label or a referring expression and press Ask.")
        stats = self.pipe.vasd_stats()  # the groups the answers use (repaired, if so)
        levels = list(stats)
        self.level = gui.add_dropdown("Group level", levels, initial_value="m" if "m" in levels else levels[0])
        self.group = gui.add_slider("Group", 0, max(0, stats[self.level.value].num_groups - 1), 1, 0)
        self.show_group = gui.add_button("Show group VASD")
        self.vasd_image = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="VASD")
        self.vasd_text = gui.add_markdown("")
        self.export = gui.add_button("Export selection (PLY)")
        self.snap = gui.add_button("Save view (PNG)")
        self.ask.on_click(lambda ev: self._ask(self.query_box.value, ev.client))
        self.labels.on_update(lambda ev: self._pick_label())
        self.threshold.on_update(lambda ev: self._rethreshold())
        self.show_group.on_click(lambda ev: self.show_vasd(self.level.value, int(self.group.value)))
        self.level.on_update(lambda ev: setattr(self.group, "max", max(0, self.pipe.vasd_stats()[self.level.value].num_groups - 1)))
        self.export.on_click(lambda ev: self.export_selection(ev.client))
        self.snap.on_click(lambda ev: self.save_view(ev.client))

    def _pick_label(self):
        v = self.labels.value
        if v != "(pick)":
            self.query_box.value = v
            self._ask(v, None)

    def _ask(self, text: str, client) -> None:
        text = (text or "").strip()
        if not text:
            self.status.content = "Type a query first."
            return
        self.status.content = f"Answering '{text}'..."
        try:
            t = time.perf_counter()
            self.result = self.pipe.answer(text)
            dt = time.perf_counter() - t
        except GaussDetError as e:
            self.result = None
            self.status.content = f"**No answer:** {e}"
            self.log(f"viewer: {e}")
            self.highlight(None)
            return
        if self.result.reason:  # nothing here answers it: say why
            self.status.content = f"**No answer:** {text}: {self.result.reason}"
            self.highlight(None)
            return
        if text not in self.history:
            self.history.append(text)
            self.labels.options = ["(pick)"] + self.labels_ + [h for h in self.history if h not in self.labels_]
        sel = self.highlight(self.result.scores)
        self.status.content = f"**{text}**: {int(sel.sum()):,} Gaussians selected ({dt * 1000:.0f} ms)"

    def selection(self, scores: np.ndarray | None = None) -> np.ndarray:
        s = self.result.scores if scores is None and self.result is not None else scores
        if s is None:
            return np.zeros(len(self.scene.gaussians), bool)
        return s >= float(self.threshold.value)

    def highlight(self, scores: np.ndarray | None) -> np.ndarray:
        sel = self.selection(scores)
        shown = sel[self.index]
        rgb = self.base_rgb * (0.35 if shown.any() else 1.0)
        rgb[shown] = 0.35 * self.base_rgb[shown] + 0.65 * HIGHLIGHT
        self.splats.rgbs = rgb.astype(np.float32)
        return sel

    def _rethreshold(self):
        if self.result is not None:
            sel = self.highlight(self.result.scores)
            self.status.content = f"**{self.result.query}**: {int(sel.sum()):,} Gaussians at threshold {self.threshold.value:.2f}"

    def show_vasd(self, level: str, group: int) -> None:
        """Bar chart of a group's VASD (background first) and its top views."""
        d = self.pipe.label_vasd()[level].distribution(self.pipe.config.query.topk)
        if not 0 <= group < len(d):
            self.status.content = f"level {level} has {len(d)} groups"
            return
        names = ["background"] + self.labels_
        fig, ax = plt.subplots(figsize=(4, 2.6))
        ax.bar(range(len(names)), d[group], color=["#888888"] + ["#1A6566"] * (len(names) - 1))
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, rotation=60, ha="right", fontsize=7)
        ax.set_ylim(0, 1)
        ax.set_title(f"group {group} (level {level})", fontsize=9)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90)
        plt.close(fig)
        self.vasd_image.image = np.asarray(Image.open(buf).convert("RGB"))
        vs = self.pipe.vasd_stats()[level]
        top = np.argsort(-vs.visibility[:, group], kind="stable")[:5]
        self.vasd_text.content = "Top views: " + ", ".join(
            f"{vs.view_names[i]} ({vs.visibility[i, group]:.2f})" for i in top)
        sel = vs.group_ids == group
        self.splats.rgbs = np.where(sel[self.index][:, None], 0.35 * self.base_rgb + 0.65 * HIGHLIGHT,
                                    0.35 * self.base_rgb).astype(np.float32)

    def jump_to(self, cam, client) -> None:
        c2w = np.linalg.inv(cam.viewmat)
        targets = [client] if client is not None else list(self.server.get_clients().values())
        for cl in targets:
            with cl.atomic():
                cl.camera.fov = float(2 * np.arctan(cam.height / 2 / cam.K[1, 1]))
                cl.camera.wxyz = rotmat_wxyz(c2w[:3, :3])
                cl.camera.position = c2w[:3, 3]

    def export_selection(self, client=None) -> Path | None:
        if self.result is None:
            self.status.content = "Nothing selected yet."
            return None
        path = self.pipe.store.save_segment(self.result.query, self.scene.gaussians.subset(self.selection()))
        if client is not None:
            client.send_file_download(path.name, path.read_bytes())
        self.status.content = f"Saved {path}"
        return path

    def save_view(self, client) -> Path | None:
        """Render the client's current camera with GaussDet's renderer, selection tinted."""
        if client is None:
            return None
        cam = client.camera
        w = 960
        h = max(1, int(round(w / max(cam.aspect, 1e-6))))
        f = 0.5 * h / np.tan(0.5 * cam.fov)
        R = quat_rotmats(np.asarray(cam.wxyz, np.float64)[None])[0]
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R, np.asarray(cam.position)
        view = Camera("viewer", np.linalg.inv(c2w), intrinsics(f, f, w / 2, h / 2), w, h)
        img = to_uint8(render_view(self.pipe.scene_tensors, view).colors)
        if self.result is not None:
            st = self.pipe.scene_tensors
            sel = torch.as_tensor(self.selection()[:, None].astype(np.float32), device=st.means.device)
            m = render_view(st, view, features=sel).colors[..., 0].cpu().numpy() >= 0.5
            img = overlay(img, m)
        path = self.out / "views" / f"view_{int(time.time())}.png"
        save_png(path, img)
        client.send_file_download(path.name, path.read_bytes())
        self.status.content = f"Saved {path}"
        return path

    def serve_forever(self) -> None:
        self.log(f"GaussDet viewer on http://{self.server.get_host()}:{self.server.get_port()} "
                 f"(loaded in {self.load_seconds:.1f} s; Ctrl-C to stop)")
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            self.server.stop()

    def stop(self) -> None:
        self.server.stop()
