"""megapose-download against a local HTTP server serving a stand-in megapose-models/ folder (no network)."""
from __future__ import annotations

import http.server
import os
import threading
from pathlib import Path

import pytest

from megapose_core.cli import download
from megapose_core.models.named_models import NAMED_MODELS

RUN_IDS = ["coarse-rgb-906902141", "refiner-rgb-653307694", "refiner-rgbd-288182519"]


class _Server:
    """Directory listings, HEAD, byte ranges; `cut_after` truncates the next body to that many bytes once."""

    def __init__(self, root: Path):
        self.root = root
        self.requests: list[tuple[str, str, str | None]] = []   # (method, path, Range header)
        self.cut_after: int | None = None
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def _target(self):
                return server.root / self.path.lstrip("/")

            def _listing(self, folder: Path) -> bytes:
                links = "".join(f'<a href="{p.name}{"/" if p.is_dir() else ""}">{p.name}</a>\n'
                                for p in sorted(folder.iterdir()))
                return f'<html><body><a href="../">../</a>\n<a href="?C=N;O=D">Name</a>\n{links}</body></html>'.encode()

            def do_HEAD(self):
                server.requests.append(("HEAD", self.path, None))
                target = self._target()
                if not target.is_file():
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Length", str(target.stat().st_size))
                self.end_headers()

            def do_GET(self):
                rng = self.headers.get("Range")
                server.requests.append(("GET", self.path, rng))
                target = self._target()
                if target.is_dir():
                    body = self._listing(target)
                    self.send_response(200)
                    self.send_header("Content-Type", "text/html")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                    return
                if not target.is_file():
                    self.send_error(404)
                    return
                data = target.read_bytes()
                start = int(rng.split("=")[1].split("-")[0]) if rng else 0
                if start >= len(data) and rng:
                    self.send_error(416)
                    return
                body = data[start:]
                self.send_response(206 if rng else 200)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if server.cut_after is not None:
                    body, server.cut_after = body[:server.cut_after], None
                    self.wfile.write(body)
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(body)

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/megapose-models/"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture()
def server(tmp_path):
    root = tmp_path / "server"
    models = root / "megapose-models"
    for i, run_id in enumerate(RUN_IDS):
        d = models / run_id
        d.mkdir(parents=True)
        (d / "config.yaml").write_text(f"run_id: {run_id}\n")
        (d / "checkpoint.pth.tar").write_bytes(os.urandom(300_000 + 1000 * i))
        (d / "log.txt").write_text("epoch 1\n")
        (d / "checkpoint_epoch=100.pth.tar").write_bytes(b"snapshot" * 100)   # excluded, as officially
    with _Server(root) as s:
        yield s


def _same_tree(a: Path, b: Path) -> bool:
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and "epoch" not in p.name)
    got = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    return files == got and all((a / f).read_bytes() == (b / f).read_bytes() for f in files)


def test_run_ids_are_the_official_three():
    assert download.official_run_ids() == RUN_IDS
    assert {r for m in NAMED_MODELS.values() for r in m.run_ids} == set(RUN_IDS)


def test_listed_files_keeps_files_only():
    html = ('<a href="../">up</a><a href="?C=M">sort</a><a href="config.yaml">c</a><a href="sub/">s</a>'
            '<a href="checkpoint_epoch%3D10.pth.tar">e</a><a href="http://x/y">x</a><a href="log.txt">l</a>'
            '<a href="config.yaml">again</a>')
    assert download.listed_files(html) == ["config.yaml", "log.txt"]


def test_downloads_every_run_folder_then_leaves_complete_files(server, tmp_path, capsys):
    out = tmp_path / "models"
    assert download.main(["--models-dir", str(out), "--base-url", server.url, "--no-progress"]) == 0
    assert _same_tree(server.root / "megapose-models", out)
    assert sorted(p.name for p in out.iterdir()) == sorted(RUN_IDS)
    assert not list(out.rglob("*.part"))
    # The loader's lookup finds what it needs.
    from megapose_core.models.named_models import resolve_named_model
    for name in NAMED_MODELS:
        resolve_named_model(name, out)

    ckpt = out / RUN_IDS[0] / "checkpoint.pth.tar"
    mtime = ckpt.stat().st_mtime_ns
    n_gets = sum(1 for m, p, _ in server.requests if m == "GET" and not p.endswith("/"))
    outcomes = download.download_models(out, server.url)
    assert {o.status for o in outcomes} == {"complete"}
    assert ckpt.stat().st_mtime_ns == mtime
    assert sum(1 for m, p, _ in server.requests if m == "GET" and not p.endswith("/")) == n_gets  # nothing fetched


def test_resumes_an_interrupted_download(server, tmp_path):
    out = tmp_path / "models"
    server.cut_after = 100_000   # the first file body stops after 100 kB
    with pytest.raises(download.DownloadError, match="interrupted|got 100000 bytes"):
        download.download_models(out, server.url, run_ids=[RUN_IDS[1]])
    cut = sorted(out.rglob("*.part"))
    assert len(cut) == 1 and cut[0].stat().st_size == 100_000   # kept for the next run
    before = cut[0].stat().st_size
    outcomes = download.download_models(out, server.url, run_ids=[RUN_IDS[1]])
    resumed = [o for o in outcomes if o.status == "resumed"]
    assert [o.path.name + ".part" for o in resumed] == [cut[0].name]
    assert any(rng == f"bytes={before}-" for _, _, rng in server.requests)
    assert _same_tree(server.root / "megapose-models" / RUN_IDS[1], out / RUN_IDS[1])


def test_wrong_size_file_is_fetched_again(server, tmp_path):
    out = tmp_path / "models"
    download.download_models(out, server.url, run_ids=[RUN_IDS[0]])
    ckpt = out / RUN_IDS[0] / "checkpoint.pth.tar"
    ckpt.write_bytes(b"truncated")
    outcomes = {o.path.name: o.status for o in download.download_models(out, server.url, run_ids=[RUN_IDS[0]])}
    assert outcomes["checkpoint.pth.tar"] == "downloaded" and outcomes["config.yaml"] == "complete"
    assert ckpt.read_bytes() == (server.root / "megapose-models" / RUN_IDS[0] / "checkpoint.pth.tar").read_bytes()


def test_offline_gives_a_clear_error(tmp_path, capsys):
    import socket
    with socket.socket() as s:   # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = download.main(["--models-dir", str(tmp_path / "m"), "--base-url", f"http://127.0.0.1:{port}/x/",
                          "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1
    assert "cannot reach the server" in err and "offline" in err and f"127.0.0.1:{port}" in err


def test_progress_is_reported_per_file(server, tmp_path):
    seen = {}

    def progress(total, already, name):
        seen[name] = [total, already, 0]

        def tick(n):
            seen[name][2] += n
        return tick
    download.download_models(tmp_path / "m", server.url, run_ids=[RUN_IDS[2]], progress=progress)
    src = server.root / "megapose-models" / RUN_IDS[2]
    assert seen == {p.name: [p.stat().st_size, 0, p.stat().st_size] for p in src.iterdir() if "epoch" not in p.name}
