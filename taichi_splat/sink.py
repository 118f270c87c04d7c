"""Frame sinks: PNG sequences and MP4 files, written so a crash never leaves a
half-written file under a final name; plus a small progress reporter.

Every sink takes frames as uint8 (H, W, 3) arrays (row 0 the top), as
``SplatRenderer.to_numpy()`` returns, and is a context manager.
"""
import contextlib
import errno
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["FrameSink", "PngSequenceSink", "Mp4Sink", "MultiSink", "Progress", "even_size", "check_output_file",
           "check_output_dir"]


def _as_frame(frame) -> np.ndarray:
    a = np.asarray(frame)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"a frame must be (H, W, 3) or (H, W, 4), got shape {a.shape}")
    if a.dtype != np.uint8:
        if np.issubdtype(a.dtype, np.floating):
            a = (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        else:
            a = np.clip(a, 0, 255).astype(np.uint8)
    return a[:, :, :3]


def even_size(width: int, height: int) -> tuple[int, int]:
    """The even size (rounded up) that yuv420p video needs."""
    return width + (width & 1), height + (height & 1)


# --------------------------------------------------------------------------- output checks
def check_output_dir(path, what: str) -> Path:
    """Make sure files can be written in directory `path` (created if missing),
    before any work is done; InputError naming `what`, the path and the reason."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{what} {path}: exists and is not a directory")
    _make_dirs(path, what, path)
    _probe(path, what, path)
    return path


def check_output_file(path, what: str) -> Path:
    """Make sure a file can be created at `path` (its directory is created if
    missing), before any work is done; InputError naming `what`, the path and the reason."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} {path}: is a directory; give a file path")
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise InputError(f"{what} {path}: {parent} is not a directory")
    _make_dirs(parent, what, path)
    _probe(parent, what, path)
    return path


def _reason(exc: OSError, directory: Path) -> str:
    if exc.errno == errno.ENOENT and directory.is_dir():
        return "its file system does not allow new files"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return "permission denied"
    return (exc.strerror or str(exc)).lower()


def _make_dirs(directory: Path, what: str, named: Path) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError(f"{what} {named}: part of the path {directory} is a file, not a directory") from None
    except OSError as exc:
        raise InputError(f"{what} {named}: cannot create the directory {exc.filename or directory}: "
                         f"{_reason(exc, Path(exc.filename or directory).parent)}") from None


def _probe(directory: Path, what: str, named: Path) -> None:
    probe = None
    try:
        fd, probe = tempfile.mkstemp(prefix=".taichi_splat-write-check-", dir=directory)
        os.close(fd)
    except OSError as exc:
        raise InputError(f"{what} {named}: cannot write in {directory}: {_reason(exc, directory)}") from None
    finally:
        if probe is not None:
            os.unlink(probe)


class FrameSink:
    """Base: ``write(frame)``, ``close()``, ``abort()``; a context manager that
    closes on success and aborts on an exception."""

    frames_written = 0

    def write(self, frame) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        pass

    def abort(self) -> None:
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


class PngSequenceSink(FrameSink):
    """Writes ``<dir>/<prefix>00000.png``, ``...00001.png``, ... Each file goes
    to a temporary name first and is moved into place with os.replace, so an
    interrupted run leaves every earlier frame intact and no partial PNG."""

    def __init__(self, directory, prefix: str = "frame_", start: int = 0, digits: int = 5):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.index = int(start)
        self.digits = int(digits)
        self.frames_written = 0
        self.paths: list[Path] = []

    def path_for(self, index: int) -> Path:
        return self.dir / f"{self.prefix}{index:0{self.digits}d}.png"

    def write(self, frame) -> None:
        import imageio.v3 as iio

        a = _as_frame(frame)
        final = self.path_for(self.index)
        fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=".partial.png", dir=self.dir)
        os.close(fd)
        try:
            # A Ctrl-C inside imageio can strike while its Pillow plugin is half
            # built; its __del__ then prints a traceback. A frame takes
            # milliseconds: the interrupt is raised as soon as it is written.
            with no_interrupts():
                iio.imwrite(tmp, a, extension=".png")
                os.replace(tmp, final)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        self.paths.append(final)
        self.index += 1
        self.frames_written += 1


class Mp4Sink(FrameSink):
    """H.264 MP4 through the ffmpeg executable that imageio-ffmpeg ships (libx264,
    yuv420p), fed raw RGB frames on a pipe.

    ``size`` is the (width, height) of the frames given; odd sizes are padded
    to even by repeating the last column/row (``odd='pad'``) or cropped
    (``odd='crop'``). ``quality`` is imageio's 0..10 scale (10 best). The video
    is written to ``.<name>.partial.mp4`` beside the target and renamed on a
    successful close; on an exception inside the ``with`` block (or
    ``abort()``) ffmpeg is killed and waited for, then the partial file is
    deleted, so nothing is left behind. ffmpeg runs in its own session, so a
    Ctrl-C at the terminal reaches only Python, which then cleans up; its
    messages go to a temporary log (shown in errors) unless ``verbose``.
    """

    def __init__(self, path, fps: float = 30.0, size=None, quality: float = 8.0, odd: str = "pad",
                 codec: str = "libx264", verbose: bool = False):
        self.path = Path(path)
        if self.path.suffix.lower() != ".mp4":
            raise ValueError(f"Mp4Sink path must end in .mp4: {self.path}")
        if odd not in ("pad", "crop"):
            raise ValueError("odd must be 'pad' or 'crop'")
        if fps <= 0:
            raise ValueError("fps must be positive")
        if not 0 <= quality <= 10:
            raise ValueError(f"quality must be in [0, 10], got {quality!r}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = float(fps)
        self.quality = quality
        self.odd = odd
        self.codec = codec
        self.verbose = verbose
        self.size = tuple(size) if size is not None else None
        self.tmp_path = self.path.with_name(f".{self.path.stem}.partial.mp4")
        self._proc = None
        self._log = None
        self._closed = False
        self.frames_written = 0

    @property
    def out_size(self) -> tuple[int, int] | None:
        """(width, height) of the encoded video."""
        if self.size is None:
            return None
        w, h = self.size
        if self.odd == "pad":
            return even_size(w, h)
        return max(2, w - (w & 1)), max(2, h - (h & 1))

    def _fit(self, a: np.ndarray) -> np.ndarray:
        h, w = a.shape[:2]
        if self.size is None:
            self.size = (w, h)
        if (w, h) != tuple(self.size):
            raise ValueError(f"frame size {w}x{h} differs from the sink's {self.size[0]}x{self.size[1]}")
        ow, oh = self.out_size
        if self.odd == "crop":
            return np.ascontiguousarray(a[:oh, :ow])
        if (ow, oh) != (w, h):
            a = np.pad(a, ((0, oh - h), (0, ow - w), (0, 0)), mode="edge")
        return np.ascontiguousarray(a)

    def command(self) -> list[str]:
        """The ffmpeg command line (needs the frame size, known from the first frame)."""
        import imageio_ffmpeg

        w, h = self.out_size
        fps = Fraction(self.fps).limit_denominator(1001)
        if self.codec == "libx264":  # imageio's mapping of its 0..10 quality
            rate = ["-crf", str(int((1 - self.quality / 10.0) * 51))]
        else:
            rate = ["-qscale:v", str(int((1 - self.quality / 10.0) * 30) + 1)]
        return [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-hide_banner",
                "-loglevel", "info" if self.verbose else "error",
                "-f", "rawvideo", "-vcodec", "rawvideo", "-s", f"{w}x{h}", "-pix_fmt", "rgb24",
                "-r", str(fps), "-i", "-", "-an", "-vcodec", self.codec, "-pix_fmt", "yuv420p", *rate,
                "-f", "mp4", str(self.tmp_path)]

    def _open(self) -> None:
        if self.tmp_path.exists():
            self.tmp_path.unlink()
        cmd = self.command()
        self._log = None if self.verbose else tempfile.TemporaryFile()
        with no_interrupts():  # the process object is kept before a Ctrl-C can strike
            self._proc = subprocess.Popen(
                cmd, stdin=subprocess.PIPE, stdout=None if self.verbose else subprocess.DEVNULL,
                stderr=self._log, start_new_session=True)

    def _ffmpeg_message(self) -> str:
        if self._log is None:
            return "see its messages above"
        self._log.seek(0)
        lines = [ln.strip() for ln in self._log.read().decode("utf-8", "replace").splitlines() if ln.strip()]
        return lines[-1] if lines else "no message"

    def _failed(self, what: str) -> RuntimeError:
        rc = self._proc.poll() if self._proc is not None else None
        msg = f"ffmpeg failed {what} {self.path}" + (f" (exit code {rc})" if rc is not None else "")
        return RuntimeError(f"{msg}: {self._ffmpeg_message()}")

    def write(self, frame) -> None:
        if self._closed:
            raise RuntimeError("write to a closed Mp4Sink")
        a = self._fit(_as_frame(frame))
        if self._proc is None:
            self._open()
        try:
            self._proc.stdin.write(a.tobytes())
        except (BrokenPipeError, OSError):
            self._proc.wait()
            raise self._failed("writing") from None
        self.frames_written += 1

    def close(self) -> None:
        if self._closed:
            return
        if self._proc is None:  # no frames: no file
            self._closed = True
            return
        try:
            try:
                self._proc.stdin.close()
            except (BrokenPipeError, OSError):
                pass
            rc = self._proc.wait()
            if rc != 0:
                raise self._failed("finishing")
            os.replace(self.tmp_path, self.path)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        self._release()

    def abort(self) -> None:
        """Kill ffmpeg, wait for it (so it cannot write after this) and delete the partial file."""
        if self._closed:
            return
        with no_interrupts():
            self._closed = True
            if self._proc is not None:
                if self._proc.poll() is None:
                    self._proc.kill()
                self._proc.wait()
                try:
                    self._proc.stdin.close()
                except (BrokenPipeError, OSError):
                    pass
            self._remove_tmp()
            self._release()

    def _release(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None
        self._proc = None

    def _remove_tmp(self) -> None:
        try:
            self.tmp_path.unlink()
        except FileNotFoundError:
            pass


@contextlib.contextmanager
def no_interrupts():
    """Hold off SIGINT (Ctrl-C) in the main thread for a few lines that must not be
    cut in half (start a child and keep its handle; kill it and delete its file);
    a Ctrl-C that arrives meanwhile is raised as soon as the block ends.

    The handler defers it; a signal mask would not do: with SIGINT masked in the
    main thread the kernel hands it to another thread (Taichi's workers), whose C
    handler does not wake the main thread's interpreter, so the Ctrl-C was raised
    inside the block at the next sleep or read, or noticed late."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    if previous is None:  # a handler not installed from Python: it cannot be put back
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        previous = signal.SIG_DFL
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            signal.raise_signal(signal.SIGINT)  # to the handler in place before (KeyboardInterrupt)


class MultiSink(FrameSink):
    """Fans every frame out to several sinks (e.g. PNGs and an MP4)."""

    def __init__(self, *sinks: FrameSink):
        self.sinks = [s for s in sinks if s is not None]
        self.frames_written = 0

    def write(self, frame) -> None:
        a = _as_frame(frame)
        for s in self.sinks:
            s.write(a)
        self.frames_written += 1

    def close(self) -> None:
        err = None
        for s in self.sinks:
            try:
                s.close()
            except BaseException as e:  # close the rest, then re-raise
                err = err or e
        if err is not None:
            raise err

    def abort(self) -> None:
        for s in self.sinks:
            try:
                s.abort()
            except Exception:
                pass


class Progress:
    """Frames done / total, frames per second and ETA on stderr, at most
    ``max_rate`` lines per second (and always the last one); ``quiet`` silences it."""

    def __init__(self, total: int | None = None, label: str = "frames", quiet: bool = False, max_rate: float = 2.0, stream=None, clock=time.monotonic):
        self.total = total
        self.label = label
        self.quiet = quiet
        self.min_interval = 1.0 / max_rate if max_rate > 0 else 0.0
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock
        self.start = clock()
        self.done = 0
        self._last = None
        self.lines = 0

    def update(self, n: int = 1) -> None:
        self.done += n
        now = self.clock()
        final = self.total is not None and self.done >= self.total
        if self._last is None or final or now - self._last >= self.min_interval:
            self._last = now
            self._emit(now)

    def line(self, now: float | None = None) -> str:
        now = self.clock() if now is None else now
        el = max(now - self.start, 1e-9)
        fps = self.done / el
        if self.total:
            pct = 100.0 * self.done / self.total
            eta = (self.total - self.done) / fps if fps > 0 else float("inf")
            eta_s = "?" if not np.isfinite(eta) else f"{eta:.1f}s"
            return f"{self.label} {self.done}/{self.total} ({pct:.0f}%)  {fps:.1f} fps  ETA {eta_s}"
        return f"{self.label} {self.done}  {fps:.1f} fps"

    def _emit(self, now: float) -> None:
        if self.quiet:
            return
        print(self.line(now), file=self.stream, flush=True)
        self.lines += 1

    def finish(self) -> None:
        if self._last is None or (self.total is None or self.done < self.total):
            self._emit(self.clock())
