"""``megapose-download --models-dir DIR``: the official MegaPose run folders, without the official code.

Fetches the three run folders that the published models use (``named_models.NAMED_MODELS``: one RGB
coarse network, an RGB and an RGB-D refiner) from the official server into ``DIR/<run folder>/``, as the
official ``download --megapose_models`` does (every file of each folder but the ``*epoch*`` snapshots).
``--base-url`` is the folder that holds the run folders (a mirror, or a local copy served over HTTP).

- The files of a run folder are read from the server's directory listing (the links of its HTML index);
  ``config.yaml`` and ``checkpoint.pth.tar`` are fetched even when a listing does not name them.
- A file whose local size equals the server's ``Content-Length`` is complete and left untouched.
- A download goes to ``<file>.part`` and resumes from its end (HTTP ``Range``) after an interruption; the
  file takes its final name only once its size matches the announced one.
- Errors (no network, a missing file, a size mismatch) end with a one-line reason and exit code 1.
"""
from __future__ import annotations

import argparse
import sys
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path
from typing import Callable, Iterable

OFFICIAL_BASE_URL = "https://www.paris.inria.fr/archive_ylabbeprojectsdata/megapose/megapose-models/"
REQUIRED_FILES = ("config.yaml", "checkpoint.pth.tar")  # what megapose_core.models.checkpoint reads
EXCLUDED_SUBSTRING = "epoch"  # the official script's --exclude "*epoch*": training snapshots
CHUNK_BYTES = 1 << 20
TIMEOUT_S = 30.0


class DownloadError(RuntimeError):
    """A download that cannot be completed; the message says which file and why."""


@dataclass(frozen=True)
class FileOutcome:
    """What happened to one file: ``status`` is downloaded | resumed | complete (left untouched)."""
    path: Path
    status: str
    size: int


def official_run_ids() -> list[str]:
    """Run folder names of every published model, each once, in registry order."""
    from megapose_core.models.named_models import NAMED_MODELS
    run_ids: list[str] = []
    for model in NAMED_MODELS.values():
        for run_id in model.run_ids:
            if run_id not in run_ids:
                run_ids.append(run_id)
    return run_ids


class _LinkParser(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag == "a":
            href = dict(attrs).get("href")
            if href:
                self.links.append(href)


def listed_files(index_html: str) -> list[str]:
    """File names linked from a directory index page: no sub-folders, parent links, queries or absolute
    links, and no ``*epoch*`` snapshot; in page order, each once."""
    parser = _LinkParser()
    parser.feed(index_html)
    names: list[str] = []
    for href in parser.links:
        name = urllib.parse.unquote(href.split("#")[0])
        if (not name or name.startswith(("?", "/", ".")) or "://" in name or name.endswith("/") or "/" in name
                or EXCLUDED_SUBSTRING in name or name in names):
            continue
        names.append(name)
    return names


def _open(url: str, start: int = 0):
    request = urllib.request.Request(url, headers={"User-Agent": "megapose-download"})
    if start > 0:
        request.add_header("Range", f"bytes={start}-")
    return urllib.request.urlopen(request, timeout=TIMEOUT_S)


def _reason(e: Exception) -> str:
    if isinstance(e, urllib.error.HTTPError):
        return f"HTTP {e.code} {e.reason}"
    if isinstance(e, urllib.error.URLError):
        return f"cannot reach the server ({e.reason}): offline, or a wrong --base-url?"
    return f"{type(e).__name__}: {e}"


def remote_size(url: str) -> int | None:
    """``Content-Length`` of `url` from a HEAD request, None when the server does not say."""
    request = urllib.request.Request(url, method="HEAD", headers={"User-Agent": "megapose-download"})
    with urllib.request.urlopen(request, timeout=TIMEOUT_S) as response:
        length = response.headers.get("Content-Length")
    return int(length) if length is not None else None


def download_file(url: str, dest: Path, progress: Callable[[int, int, str], Callable[[int], None]] | None = None
                  ) -> FileOutcome:
    """Fetch `url` into `dest` (see the module docstring: complete files untouched, resume, size check).

    `progress(total_bytes, already_bytes, name)` returns a callback called with each chunk's size.

    Raises:
        DownloadError: the server cannot be reached, answers an error, or the size does not match.
    """
    part = dest.with_name(dest.name + ".part")
    try:
        size = remote_size(url)
    except urllib.error.HTTPError as e:
        if e.code not in (405, 501):   # a server without HEAD: the size is checked against the GET's length
            raise DownloadError(f"{url}: {_reason(e)}") from None
        size = None
    except Exception as e:
        raise DownloadError(f"{url}: {_reason(e)}") from None
    if size is not None and dest.is_file() and dest.stat().st_size == size:
        return FileOutcome(dest, "complete", size)
    start = part.stat().st_size if part.is_file() else 0
    if size is not None and start > size:  # a stale partial file of another version
        part.unlink()
        start = 0
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        response = _open(url, start)
    except urllib.error.HTTPError as e:
        if e.code != 416:   # 416: the .part already holds every byte
            raise DownloadError(f"{url}: {_reason(e)}") from None
        response = None
    except Exception as e:
        raise DownloadError(f"{url}: {_reason(e)}") from None
    resumed = start > 0
    if response is not None:
        with response:
            if start > 0 and response.status != 206:   # the server ignores Range: start again
                start, resumed = 0, False
            tick = progress(size or 0, start, dest.name) if progress is not None else None
            try:
                with open(part, "ab" if start > 0 else "wb") as f:
                    while chunk := response.read(CHUNK_BYTES):
                        f.write(chunk)
                        if tick is not None:
                            tick(len(chunk))
                if tick is not None:
                    tick(0)   # done: close the bar
            except Exception as e:   # the .part is kept: the next run resumes from its end
                raise DownloadError(f"{url}: interrupted after {part.stat().st_size} bytes: {_reason(e)}") from None
    got = part.stat().st_size
    if size is not None and got != size:
        raise DownloadError(f"{url}: got {got} bytes, the server announced {size} (run again to resume)")
    part.replace(dest)
    return FileOutcome(dest, "resumed" if resumed else "downloaded", got)


def run_folder_files(base_url: str, run_id: str) -> list[str]:
    """Files of one run folder: its listing (see `listed_files`), at least REQUIRED_FILES."""
    url = urllib.parse.urljoin(base_url, run_id + "/")
    try:
        with _open(url) as response:
            names = listed_files(response.read().decode("utf-8", errors="replace"))
    except urllib.error.HTTPError:
        names = []   # no listing: the required files only
    except Exception as e:
        raise DownloadError(f"{url}: {_reason(e)}") from None
    return [n for n in REQUIRED_FILES if n not in names] + names


def download_models(models_dir: Path, base_url: str = OFFICIAL_BASE_URL, run_ids: Iterable[str] | None = None,
                    progress=None) -> list[FileOutcome]:
    """Every file of every run folder into ``models_dir/<run_id>/``; the outcomes, in order."""
    base_url = base_url if base_url.endswith("/") else base_url + "/"
    outcomes = []
    for run_id in (official_run_ids() if run_ids is None else list(run_ids)):
        for name in run_folder_files(base_url, run_id):
            url = urllib.parse.urljoin(base_url, f"{run_id}/{urllib.parse.quote(name)}")
            outcomes.append(download_file(url, Path(models_dir) / run_id / name, progress))
    return outcomes


def _tqdm_progress(total: int, already: int, name: str):
    from tqdm import tqdm
    bar = tqdm(total=total or None, initial=already, unit="B", unit_scale=True, unit_divisor=1024, desc=name,
               leave=False, file=sys.stderr)
    return lambda n: bar.update(n) if n else bar.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="megapose-download", description=__doc__.splitlines()[0])
    parser.add_argument("--models-dir", type=Path, required=True,
                        help="where the run folders go (DIR/<run folder>/); pass it as the node's models_dir")
    parser.add_argument("--base-url", default=OFFICIAL_BASE_URL,
                        help=f"folder that holds the run folders (default: the official server, {OFFICIAL_BASE_URL})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    try:
        outcomes = download_models(args.models_dir, args.base_url,
                                   progress=None if args.no_progress else _tqdm_progress)
    except DownloadError as e:
        print(f"megapose-download: {e}", file=sys.stderr)
        return 1
    for o in outcomes:
        print(f"{o.status:>10}  {o.size:>12}  {o.path}")
    print(f"models in {args.models_dir}: pass models_dir:={args.models_dir} with model:=megapose-1.0-RGB "
          "(or another official name)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
