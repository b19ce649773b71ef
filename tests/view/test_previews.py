"""Plots (titles, units, zero lines, FAP choice, twin rows) and the GIF/MP4 previews, read back with Pillow and
ffmpeg rather than with the code that wrote them."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from visemespace.daemon.cli.main import main
from visemespace.daemon.cli.plots import fap_rows, faps_figure, modes_figure, parse_fap_list, visemes_figure
from visemespace.daemon.cli.preview import ffmpeg, sample_frames, write_preview
from visemespace.daemon.core.model import Model
from visemespace.daemon.view.contours import mouth_gap_points, mouth_opening

DATA = Path(__file__).resolve().parents[2] / "daemon" / "data"
Image = pytest.importorskip("PIL.Image")


@pytest.fixture(scope="module")
def model() -> Model:
    return Model.load(DATA / "jaw-model.npz")


def jaw_motion(model: Model, n: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """(pcs, times): PC1 swinging over +-2 sigma at 25 fps."""
    pcs = np.zeros((n, model.space.k))
    pcs[:, 0] = 2.0 * np.sqrt(model.space.eigenvalues[0]) * np.sin(np.linspace(0, 2 * np.pi, n))
    return pcs, np.arange(n) / 25.0


def test_parse_fap_list() -> None:
    assert parse_fap_list("3,5,39-42") == [3, 5, 39, 40, 41, 42]
    assert parse_fap_list("3, 3,4") == [3, 4]
    for bad in ("3,x", "42-39", "99", "0"):
        with pytest.raises(ValueError):
            parse_fap_list(bad)


def test_fap_rows_merge_identical_twins() -> None:
    numbers = [3, 4, 5, 51, 52]
    v = np.array([[1, 2, 3, 2, 9], [4, 5, 6, 5, 8]])
    rows = fap_rows(numbers, v, [3, 4, 51, 5])
    assert rows == [([3], 0), ([4, 51], 1), ([5], 2)]  # 5 and 52 differ: two rows; 52 not chosen
    assert fap_rows(numbers, v, [4]) == [([4, 51], 1)]  # the unchosen identical twin is named on the row
    assert fap_rows(numbers, v) == [([3], 0), ([5], 2)]  # the default set, where computed
    with pytest.raises(ValueError, match="not in the file"):
        fap_rows(numbers, v, [6])


def test_figures_have_titles_units_and_zero_lines(model: Model) -> None:
    fig = modes_figure(model, 2, name="jaw-model.npz")
    assert "jaw-model.npz" in fig.get_suptitle() and model.layout_name in fig.get_suptitle()
    face_axes = fig.axes[:4]
    assert all("mm" in ax.get_xlabel() and "mm" in ax.get_ylabel() for ax in face_axes)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels[0] == "neutral" and "mean" in labels  # drawn distinctly, both named
    cut = [t.get_text() for t in fig.axes[-1].texts]
    assert any("cut-off" in t and f"{model.space.k} components" in t for t in cut)

    t = np.arange(100) / 60.0
    values = np.stack([np.sin(t) * 500, np.cos(t) * 20, np.cos(t) * 20], axis=1).astype(int)
    fig = faps_figure(t, [3, 4, 51], values, show=[3, 4, 51], title="take.c3d, model m.npz")
    assert fig.get_suptitle() == "FAP tracks: take.c3d, model m.npz"
    assert len(fig.axes) == 2 and fig.axes[1].get_title(loc="left").startswith("4/51 ")
    for ax in fig.axes:
        assert ax.get_ylabel() == "FAP units"
        assert any(np.allclose(line.get_ydata(), 0.0) for line in ax.get_lines())  # the zero line
    assert fig.axes[-1].get_xlabel() == "time (s)"

    from visemespace.daemon.speech.keyframes import model_keyframes

    faces = model.faces(model_keyframes(model).keys)
    fig = visemes_figure(model, faces, [f"v{i}" for i in range(len(faces))], name="jaw-model.npz")
    ax = fig.axes[0]
    width = abs(np.subtract(*ax.get_xlim()))
    assert width < 120  # zoomed on the mouth (mm), not the whole face
    assert "mm" in fig.axes[-1].get_xlabel() and "mm" in fig.axes[0].get_ylabel()


def test_cli_plots_and_preview_files(model: Model, tmp_path: Path, capsys) -> None:
    from visemespace.drivers.recordings import load_recording, save_recording

    take = save_recording(load_recording(DATA / "jaw.c3d").slice(300, 480), tmp_path / "jaw3s.csv")
    out = tmp_path / "j.fap"
    assert main(["fap", str(take), "--model", str(DATA / "jaw-model.npz"), "--out", str(out),
                 "--plot", str(tmp_path / "f.png"), "--faps", "3,4,51,39-42", "--preview",
                 str(tmp_path / "p.gif")]) == 0
    with Image.open(tmp_path / "f.png") as im:
        assert im.size[0] >= 800 and im.size[1] >= 6 * 100  # 6 rows: 3, 4/51, 39, 40, 41, 42
    with Image.open(tmp_path / "p.gif") as im:
        assert im.n_frames == 75  # 3 s at 25 fps
    assert main(["fap", str(DATA / "jaw.c3d"), "--model", str(DATA / "jaw-model.npz"), "--out", str(out),
                 "--plot", str(tmp_path / "g.png"), "--faps", "48"]) == 2
    assert "does not compute FAP(s) 48" in capsys.readouterr().err
    assert main(["fap", str(DATA / "jaw.c3d"), "--model", str(DATA / "jaw-model.npz"), "--out", str(out),
                 "--preview", str(tmp_path / "p.avi")]) == 2
    assert ".gif or .mp4" in capsys.readouterr().err


def test_sample_frames() -> None:
    t = np.arange(61) / 60.0
    idx = sample_frames(t, 25.0)
    assert len(idx) == 26 and idx[0] == 0 and idx[-1] == 60
    np.testing.assert_allclose(t[idx], np.arange(26) / 25.0, atol=1 / 120 + 1e-12)


def test_gif_preview_follows_the_mouth(model: Model, tmp_path: Path) -> None:
    pcs, times = jaw_motion(model)
    path = write_preview(tmp_path / "a.gif", model, pcs, times, title="test")
    with Image.open(path) as im:
        assert im.n_frames == 50 and im.info["duration"] == 40
        frames = []
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("L"), dtype=np.int16))
    # the picture changes with the face, and comes back when the face does (frame 0 and the last are alike)
    opening = mouth_opening(model.faces(pcs), mouth_gap_points(model.points_index))
    diff = [np.abs(f - frames[0]).mean() for f in frames]
    assert max(diff) > 0.3
    assert np.corrcoef(diff, np.abs(opening - opening[0]))[0, 1] > 0.8


@pytest.mark.skipif(ffmpeg() is None, reason="no ffmpeg (neither on PATH nor from imageio-ffmpeg)")
def test_mp4_preview_with_audio(model: Model, tmp_path: Path) -> None:
    import wave

    pcs, times = jaw_motion(model)
    wav = tmp_path / "a.wav"
    with wave.open(str(wav), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(22050)
        w.writeframes((np.sin(np.arange(44100) * 0.05) * 8000).astype("<i2").tobytes())
    path = write_preview(tmp_path / "a.mp4", model, pcs, times, audio=wav)
    probe = subprocess.run([str(ffmpeg()), "-hide_banner", "-i", str(path)], capture_output=True, text=True)
    streams = [line for line in probe.stderr.splitlines() if "Stream #" in line]
    assert any("Video: h264" in s for s in streams) and any("Audio: aac" in s for s in streams), probe.stderr
    silent = write_preview(tmp_path / "b.mp4", model, pcs, times)
    import imageio_ffmpeg

    n, secs = imageio_ffmpeg.count_frames_and_secs(str(silent))
    assert n == 50 and secs == pytest.approx(2.0, abs=0.05)


def test_animate_preview(tmp_path: Path, capsys) -> None:
    labels = tmp_path / "l.csv"
    labels.write_text("start,end,phoneme\n0.0,0.2,sil\n0.2,0.5,aa\n0.5,0.8,m\n0.8,1.0,sil\n", encoding="ascii")
    gif = tmp_path / "a.gif"
    assert main(["animate", str(labels), "--model", str(DATA / "jaw-model.npz"), "--alphabet", "arpabet",
                 "--out", str(tmp_path / "a.fap"), "--preview", str(gif)]) == 0
    out = capsys.readouterr().out
    assert f"preview -> {gif}" in out
    frames = int(re.search(r"(\d+) frames at 25 fps", out).group(1))  # 1 s of labels and the lead-in
    assert 25 <= frames <= 40
    with Image.open(gif) as im:
        assert im.n_frames == frames  # the default 25 fps: one GIF frame per animation frame


@pytest.mark.skipif(shutil.which("espeak-ng") is None, reason="espeak-ng is not installed")
def test_speak_preview(tmp_path: Path) -> None:
    target = tmp_path / "s.mp4" if ffmpeg() else tmp_path / "s.gif"
    assert main(["speak", "hello", "--model", str(DATA / "jaw-model.npz"), "--preview", str(target)]) == 0
    assert target.stat().st_size > 1000


def test_gif_preview_moves_the_brows_by_their_faps(model: Model, tmp_path: Path) -> None:
    """Markers outside the viseme space follow their FAPs when the preview is given them, else stay still."""
    n = 20
    pcs, times = np.zeros((n, model.space.k)), np.arange(n) / 25.0
    numbers = (31, 32)  # raise_l/r_i_eyebrow: brows 4.1/4.2, outside the space
    faps = np.stack([np.rint(400 * np.sin(np.linspace(0, 2 * np.pi, n)))] * 2, axis=1).astype(np.int64)

    def frames(path: Path) -> list[np.ndarray]:
        with Image.open(path) as im:
            out = []
            for k in range(im.n_frames):
                im.seek(k)
                out.append(np.asarray(im.convert("L"), dtype=np.int16))
        return out

    still = frames(write_preview(tmp_path / "s.gif", model, pcs, times))
    moving = frames(write_preview(tmp_path / "m.gif", model, pcs, times, faps=(numbers, faps)))
    assert max(np.abs(f - still[0]).mean() for f in still) < 0.05  # nothing moves without the FAPs
    diff = [np.abs(f - moving[0]).mean() for f in moving]
    assert max(diff) > 0.05
    assert np.corrcoef(diff, np.abs(faps[:, 0] - faps[0, 0]))[0, 1] > 0.8
