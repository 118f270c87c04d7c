"""Frame sinks: PNG sequences, MP4 (atomic rename), progress."""
import io

import imageio.v2 as iio2
import imageio.v3 as iio
import numpy as np
import pytest

from taichi_splat.sink import Mp4Sink, MultiSink, PngSequenceSink, Progress, even_size


def _frames(n, w, h):
    out = []
    for k in range(n):
        a = np.zeros((h, w, 3), np.uint8)
        a[:, : (k + 1) * w // n] = (200, 60, 30)
        a[h // 2 :, :, 2] = 180
        out.append(a)
    return out


def test_png_sequence(tmp_path):
    frames = _frames(4, 33, 21)
    with PngSequenceSink(tmp_path / "png") as s:
        for f in frames:
            s.write(f)
    files = sorted((tmp_path / "png").iterdir())
    assert [p.name for p in files] == [f"frame_{k:05d}.png" for k in range(4)]
    for p, f in zip(files, frames):
        assert (iio.imread(p) == f).all()


def test_png_sequence_keeps_earlier_frames_on_error(tmp_path):
    s = PngSequenceSink(tmp_path, prefix="x_")
    s.write(_frames(1, 8, 8)[0])
    with pytest.raises(ValueError):
        s.write(np.zeros((8, 8, 7), np.uint8))
    assert [p.name for p in tmp_path.iterdir()] == ["x_00000.png"]


def test_mp4_roundtrip(tmp_path):
    path = tmp_path / "out.mp4"
    frames = _frames(6, 64, 48)
    with Mp4Sink(path, fps=12, size=(64, 48)) as s:
        for f in frames:
            s.write(f)
    assert path.exists() and not (tmp_path / ".out.partial.mp4").exists()
    got = [f for f in iio2.get_reader(str(path))]  # len() is inf for video readers
    assert len(got) == 6
    assert got[0].shape == (48, 64, 3)
    assert np.abs(got[-1].astype(int) - frames[-1]).mean() < 12


@pytest.mark.parametrize("odd", ["pad", "crop"])
def test_mp4_odd_size(tmp_path, odd):
    path = tmp_path / f"odd_{odd}.mp4"
    with Mp4Sink(path, fps=10, odd=odd) as s:
        for f in _frames(3, 37, 23):
            s.write(f)
    frame = iio2.get_reader(str(path)).get_data(0)
    h, w = frame.shape[:2]
    assert w % 2 == 0 and h % 2 == 0
    assert (w, h) == ((38, 24) if odd == "pad" else (36, 22))
    assert even_size(37, 23) == (38, 24)


def test_mp4_exception_leaves_no_file(tmp_path):
    path = tmp_path / "crash.mp4"
    with pytest.raises(RuntimeError):
        with Mp4Sink(path, fps=10) as s:
            for f in _frames(3, 32, 32):
                s.write(f)
            raise RuntimeError("simulated crash")
    assert list(tmp_path.iterdir()) == []


def test_multisink(tmp_path):
    with MultiSink(PngSequenceSink(tmp_path / "p"), Mp4Sink(tmp_path / "v.mp4", fps=5)) as m:
        for f in _frames(3, 16, 16):
            m.write(f)
    assert len(list((tmp_path / "p").iterdir())) == 3
    assert (tmp_path / "v.mp4").exists()


def test_progress_rate_limited():
    t = [0.0]
    buf = io.StringIO()
    p = Progress(total=100, stream=buf, max_rate=2.0, clock=lambda: t[0])
    for _ in range(100):
        t[0] += 0.01  # 100 fps for one second
        p.update()
    lines = buf.getvalue().strip().splitlines()
    assert 2 <= len(lines) <= 5
    assert lines[-1].startswith("frames 100/100") and "fps" in lines[-1] and "ETA" in lines[-1]
    q = io.StringIO()
    quiet = Progress(total=3, stream=q, quiet=True)
    for _ in range(3):
        quiet.update()
    quiet.finish()
    assert q.getvalue() == ""


def test_mp4_ffmpeg_failure_is_one_line_and_leaves_no_file(tmp_path):
    path = tmp_path / "bad.mp4"
    with pytest.raises(RuntimeError) as exc:
        with Mp4Sink(path, fps=10, codec="no_such_codec") as s:
            for f in _frames(3, 32, 32):
                s.write(f)
    message = str(exc.value)
    assert message.startswith("ffmpeg failed") and str(path) in message and "\n" not in message
    assert "Encoder not found" in message  # ffmpeg's own reason, its last line
    assert list(tmp_path.iterdir()) == []


def test_mp4_abort_kills_ffmpeg_and_leaves_no_file(tmp_path):
    s = Mp4Sink(tmp_path / "a.mp4", fps=10)
    s.write(_frames(1, 32, 32)[0])
    proc = s._proc
    import os
    assert os.getsid(proc.pid) != os.getsid(0)  # its own session: a terminal's Ctrl-C does not reach it
    s.abort()
    assert proc.poll() is not None  # ffmpeg has exited: it cannot write afterwards
    assert list(tmp_path.iterdir()) == []
