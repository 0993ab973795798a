"""Synthetic data: FreiHAND layout round trip, projections, determinism, atomic output."""

from __future__ import annotations

import collections
import json
import multiprocessing
import os
import signal
import time
import tracemalloc
from dataclasses import asdict

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import handuq.data.synth as synth
from handuq import signals
from handuq.cli import main
from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.data.render import rasterize
from handuq.data.scenes import SceneConfig
from handuq.data.synth import (
    CANONICAL_VIEW,
    generate_dataset,
    sample_orientation,
    sample_parameters,
)
from handuq.errors import HandUQError, InputError
from handuq.hand import HandLayer, procedural_mano
from handuq.topology import FINGERTIP_VERTEX_IDS, NUM_JOINTS

SIZE = 96


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "data"
    generate_dataset(out, n_train=6, n_eval=3, seed=11, size_px=SIZE)
    return out


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_matches_freihand(synth_dir):
    names = {str(p) for p in _files(synth_dir)}
    for split, n in (("training", 6), ("evaluation", 3)):
        for kind in ("xyz", "K", "mano", "verts", "scale", "synth"):
            assert f"{split}_{kind}.json" in names
        assert {f"{split}/rgb/{i:08d}.jpg" for i in range(n)} <= names
        mano = json.loads((synth_dir / f"{split}_mano.json").read_text())
        assert np.shape(mano) == (n, 1, 61)
    assert not list(synth_dir.parent.glob(".data.partial-*"))


@pytest.mark.parametrize("split", ["training", "evaluation"])
def test_mano_params_reproduce_joints_and_vertices(synth_dir, split):
    """xyz and verts equal MANO(61 params) with FreiHAND's convention (mean pose added)."""
    ds = FreiHAND(synth_dir, split)
    mano = np.asarray(json.loads((synth_dir / f"{split}_mano.json").read_text()))[:, 0]
    layer = HandLayer(procedural_mano(), flat_hand_mean=False)  # FreiHAND: pose + hands_mean
    t = torch.tensor(mano, dtype=torch.float32)
    with torch.no_grad():
        out = layer.forward_axis_angle(t[:, :3], t[:, 3:48], t[:, 48:58], t[:, 58:61])
    for i in range(len(ds)):
        np.testing.assert_allclose(ds[i].joints_m, out.joints_m[i].numpy(), atol=2e-6)
        np.testing.assert_allclose(ds[i].vertices_m, out.vertices_m[i].numpy(), atol=2e-6)
        np.testing.assert_allclose(
            ds[i].mano_hand_pose, mano[i, 3:48] + procedural_mano().hands_mean
        )


def test_loader_sample_dict_and_projection(synth_dir):
    xyz = np.asarray(json.loads((synth_dir / "training_xyz.json").read_text()))
    K = np.asarray(json.loads((synth_dir / "training_K.json").read_text()))
    ds = HandDataset(FreiHAND(synth_dir, "training"), crop_size=64)
    for i in range(len(ds)):
        s = ds[i]
        np.testing.assert_allclose(s["joints_m"].numpy(), xyz[i], atol=1e-6)
        np.testing.assert_allclose(s["K"].numpy(), K[i], rtol=1e-6)
        uv = np.array([K[i] @ p / (K[i] @ p)[2] for p in xyz[i]])[:, :2]  # per joint, float64
        np.testing.assert_allclose(s["joints_2d_px"].numpy(), uv, atol=1e-3)
        assert s["visibility"].shape == (NUM_JOINTS,) and 0.0 <= float(s["severity"]) <= 1.0
        assert s["img"].shape == (3, 64, 64) and s["index"] == i
        assert torch.all(s["joints_2d_crop"].abs() <= 0.5)  # the whole hand is in its crop


def test_hand_is_in_the_image_where_the_joints_project(synth_dir):
    """Fingertips are mesh vertices: their projections lie on the rendered silhouette."""
    ds = FreiHAND(synth_dir, "training")
    faces = procedural_mano().f
    for i in range(len(ds)):
        s = ds[i]
        mask = rasterize(s.vertices_m, faces, s.K, (SIZE, SIZE)).mask
        uv = (s.vertices_m[list(FINGERTIP_VERTEX_IDS)] @ s.K.T)[:, :2] / s.vertices_m[
            list(FINGERTIP_VERTEX_IDS), 2:
        ]
        for u, v in uv:
            r, c = int(round(v)), int(round(u))
            if 1 <= r < SIZE - 1 and 1 <= c < SIZE - 1:
                assert mask[r - 1 : r + 2, c - 1 : c + 2].any()


def test_side_file_and_severity_spread(tmp_path):
    out = generate_dataset(tmp_path / "d", n_train=40, seed=3, size_px=48)
    side = json.loads((out / "training_synth.json").read_text())
    severity = np.asarray(side["severity"])
    visibility = np.asarray(side["visibility"])
    assert visibility.shape == (40, NUM_JOINTS) and set(np.unique(visibility)) <= {0, 1}
    assert (severity == 0).any() and (severity > 0.3).any()
    occluded = [o for c in side["corruption"] for o in c["occluders"]]
    assert occluded and all(o["kind"] in ("finger", "palm") for o in occluded)
    # Occluded samples lose visible joints on average.
    n_occ = np.array([len(c["occluders"]) for c in side["corruption"]])
    assert visibility[n_occ > 0].mean() < visibility[n_occ == 0].mean()


def test_same_bytes_for_a_seed_with_one_or_two_workers(tmp_path):
    a = generate_dataset(tmp_path / "a", n_train=40, n_eval=2, seed=5, size_px=48, workers=1)
    b = generate_dataset(tmp_path / "b", n_train=40, n_eval=2, seed=5, size_px=48, workers=2)
    c = generate_dataset(tmp_path / "c", n_train=40, n_eval=2, seed=6, size_px=48, workers=1)
    files_a = _files(a)
    assert files_a == _files(b)
    assert files_a[next(iter(files_a))] != _files(c)[next(iter(files_a))]


def test_progress_calls_add_up_to_the_samples(tmp_path):
    calls = []
    generate_dataset(
        tmp_path / "p", n_train=40, n_eval=5, seed=0, size_px=32, progress=calls.append
    )
    assert sum(calls) == 45 and len(calls) == 3  # chunks of 32: 32 + 8 training, 5 held out


def test_output_is_atomic(tmp_path):
    def fail(_):
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        generate_dataset(tmp_path / "out", n_train=40, seed=0, size_px=48, progress=fail)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(InputError, match="full.*not empty"):
        generate_dataset(tmp_path / "full", n_train=1)


def test_cli(tmp_path, capsys):
    assert (
        main(
            [
                "synth",
                "--out",
                str(tmp_path / "c"),
                "--n",
                "2",
                "--n-eval",
                "1",
                "--size",
                "48",
                "--quiet",
            ]
        )
        == 0
    )
    assert "wrote 2 training and 1 evaluation" in capsys.readouterr().out
    assert len(FreiHAND(tmp_path / "c", "evaluation")) == 1
    assert main(["synth", "--out", str(tmp_path / "c"), "--n", "2", "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err
    missing = tmp_path / "missing.pkl"
    assert (
        main(["synth", "--out", str(tmp_path / "d"), "--n", "1", "--mano", str(missing), "--quiet"])
        == 2
    )
    assert "missing.pkl" in capsys.readouterr().err


def test_scene_config_narrows_the_views_and_keeps_the_draws():
    canonical = SceneConfig(in_plane_deg=0.0, tilt_std_deg=0.0, back_view_rate=0.0)
    for seed in range(5):
        rotvec = sample_orientation(np.random.default_rng(seed), canonical)
        np.testing.assert_allclose(
            Rotation.from_rotvec(rotvec).as_matrix(), CANONICAL_VIEW.as_matrix(), atol=1e-12
        )
    back = SceneConfig(back_view_rate=1.0, tilt_std_deg=0.0)
    # Seen from the back: the palm normal (-y in the model's frame) points away from the camera.
    for seed in range(5):
        rotation = Rotation.from_rotvec(sample_orientation(np.random.default_rng(seed), back))
        assert rotation.apply([0.0, -1.0, 0.0])[2] > 0.99
        front = Rotation.from_rotvec(
            sample_orientation(np.random.default_rng(seed), SceneConfig(tilt_std_deg=0.0))
        )
        assert front.apply([0.0, -1.0, 0.0])[2] in (pytest.approx(-1.0), pytest.approx(1.0))
    mano = procedural_mano()
    draw = [
        sample_parameters(
            np.random.default_rng(7), mano.hands_components, mano.hands_mean, 64,
            SceneConfig(pose_scale=s),
        )
        for s in (0.0, 1.0, 2.0)
    ]  # fmt: skip
    # The same draws, only the prior's size changes: pose(s) = pose(0) + s * (pose(1) - pose(0)).
    np.testing.assert_allclose(
        draw[2].hand_pose - draw[0].hand_pose,
        2 * (draw[1].hand_pose - draw[0].hand_pose),
        atol=1e-12,
    )
    assert np.abs(draw[1].hand_pose - draw[0].hand_pose).max() > 0.05
    assert np.abs(draw[0].hand_pose - mano.hands_mean).max() < 0.3  # the noise floor only
    np.testing.assert_array_equal(draw[0].global_orient, draw[2].global_orient)


def test_scene_is_recorded_and_clean_fraction_one_gives_clean_images(tmp_path):
    scene = SceneConfig(clean_fraction=1.0, in_plane_deg=10.0)
    out = generate_dataset(tmp_path / "d", n_train=12, seed=2, size_px=48, scene=scene)
    side = json.loads((out / "training_synth.json").read_text())
    assert side["scene"] == asdict(scene)
    assert np.all(np.asarray(side["severity"]) == 0.0)
    assert all(not c["occluders"] for c in side["corruption"])
    with pytest.raises(ValueError, match="clean_fraction"):
        SceneConfig(clean_fraction=1.5)
    assert SceneConfig().describe() == "defaults"
    assert scene.describe() == "in_plane_deg=10, clean_fraction=1"


def test_occluder_scale_hides_more_joints_of_the_same_hands(tmp_path):
    sides, joints = {}, {}
    for scale in (1.0, 2.0):
        scene = SceneConfig(clean_fraction=0.0, occluder_scale=scale)
        out = generate_dataset(
            tmp_path / f"s{scale:g}", n_train=16, seed=4, size_px=64, scene=scene
        )
        sides[scale] = json.loads((out / "training_synth.json").read_text())
        joints[scale] = json.loads((out / "training_xyz.json").read_text())
    assert joints[1.0] == joints[2.0]
    assert sides[2.0]["scene"]["occluder_scale"] == 2.0
    assert sides[1.0]["severity"] == sides[2.0]["severity"]
    visible = {scale: np.asarray(side["visibility"], bool) for scale, side in sides.items()}
    assert not (visible[2.0] & ~visible[1.0]).any()  # what the small occluders hide stays hidden
    assert visible[2.0].sum() < visible[1.0].sum() - 16
    with pytest.raises(ValueError, match=r"occluder_scale must be in \[0, 10\], got -1.0"):
        SceneConfig(occluder_scale=-1.0)
    assert SceneConfig(occluder_scale=2.0).describe() == "occluder_scale=2"


def test_cli_scene_options(tmp_path, capsys):
    out = tmp_path / "e"
    args = ["synth", "--out", str(out), "--n", "3", "--size", "48", "--quiet"]
    assert main([*args, "--in-plane-deg", "0", "--tilt-std-deg", "0", "--back-view-rate", "0"]) == 0
    orient = np.asarray(json.loads((out / "training_mano.json").read_text()))[:, 0, :3]
    np.testing.assert_allclose(
        Rotation.from_rotvec(orient).as_matrix(),
        np.broadcast_to(CANONICAL_VIEW.as_matrix(), (3, 3, 3)),
        atol=1e-6,
    )
    assert main([*args[:2], str(tmp_path / "f"), *args[3:], "--clean-fraction", "1.5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--clean-fraction must be in [0, 1], got 1.5" in err[0]
    assert not (tmp_path / "f").exists()


def test_cli_occluder_scale(tmp_path, capsys):
    args = ["synth", "--n", "2", "--size", "48", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "g"), "--occluder-scale", "2"]) == 0
    side = json.loads((tmp_path / "g" / "training_synth.json").read_text())
    assert side["scene"]["occluder_scale"] == 2.0
    assert main([*args, "--out", str(tmp_path / "h"), "--occluder-scale", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--occluder-scale must be in [0, 10], got -1.0" in err[0]
    assert not (tmp_path / "h").exists()


def _peak_bytes(call) -> int:
    """The peak of memory allocated (numpy's included) while ``call()`` runs."""
    tracemalloc.start()
    try:
        call()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_memory_does_not_grow_with_the_number_of_samples(tmp_path):
    """The labels are streamed chunk by chunk. Catches: the records of every sample kept until
    the end (a million samples needed tens of GB before the JSON files were written)."""
    generate_dataset(tmp_path / "warm", n_train=1, size_px=32)  # imports, caches
    one = _peak_bytes(lambda: generate_dataset(tmp_path / "a", n_train=32, size_px=32))
    eight = _peak_bytes(lambda: generate_dataset(tmp_path / "b", n_train=256, size_px=32))
    assert eight < one + 2**20, (one, eight)  # the records of 256 samples: over 5 MB


def test_nothing_per_sample_is_allocated_before_rendering(tmp_path, monkeypatch):
    """Catches: a task listed per chunk up front (``--n 1000000000`` allocated 4.4 GB)."""
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(synth.shutil, "disk_usage", lambda path: usage(10**16, 0, 10**16))

    def stop(_):
        raise signals.Stopped(signal.SIGINT)

    def run():
        with pytest.raises(signals.Stopped):
            generate_dataset(tmp_path / "d", n_train=10**8, size_px=32, progress=stop)

    assert _peak_bytes(run) < 100 * 2**20
    assert not list(tmp_path.iterdir())


def test_the_image_size_is_bounded(tmp_path):
    with pytest.raises(InputError, match=r"the image size must be in \[32, 2048\] px, got 4096"):
        generate_dataset(tmp_path / "d", n_train=1, size_px=4096)
    assert not list(tmp_path.iterdir())


def test_no_more_workers_than_chunks(tmp_path, monkeypatch):
    """Catches: eight processes started for one chunk of five samples."""
    monkeypatch.setattr(synth, "_render_in_processes", lambda *a: pytest.fail("processes"))
    generate_dataset(tmp_path / "d", n_train=5, size_px=32, workers=8)


def test_workers_start_with_the_stop_signals_blocked_and_take_the_pool_policy(
    tmp_path, monkeypatch
):
    """A stop signal reaching a worker before its policy is set would run the main process's
    raising handler there (a traceback). Catches: the workers forked with the signals
    unblocked, ``_worker_init`` not calling ``handuq.signals.pool_worker_init``."""
    init = synth._worker_init

    def recording_init(mano):
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, [])
        init(mano)
        policy = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGHUP, signal.SIGTERM)]
        (tmp_path / f"worker-{os.getpid()}").write_text(
            json.dumps([sorted(int(s) for s in blocked), [int(p) for p in policy]])
        )

    monkeypatch.setattr(synth, "_worker_init", recording_init)
    generate_dataset(tmp_path / "d", n_train=64, size_px=32, workers=2)
    records = [json.loads(p.read_text()) for p in tmp_path.glob("worker-*")]
    stops = sorted(int(s) for s in signals.STOP_SIGNALS)
    ignored, default = int(signal.SIG_IGN), int(signal.SIG_DFL)
    assert records == [[stops, [ignored, ignored, default]]] * 2


def test_no_worker_outlives_a_stopped_run(tmp_path, monkeypatch):
    """Catches: the workers not killed and joined when the run stops (they would go on
    writing into the hidden folder while it is removed)."""
    render = synth._render_chunk

    def slow(job, split, start, stop):
        if start >= 64:
            time.sleep(5)
        return render(job, split, start, stop)

    def stop(_):
        raise signals.Stopped(signal.SIGTERM)

    monkeypatch.setattr(synth, "_render_chunk", slow)
    with pytest.raises(signals.Stopped):
        generate_dataset(tmp_path / "d", n_train=160, size_px=32, workers=2, progress=stop)
    assert multiprocessing.active_children() == []
    assert not list(tmp_path.iterdir())


def test_a_signal_during_the_cleanup_still_removes_the_partial_folder(tmp_path, monkeypatch):
    """A second signal (SIGHUP after SIGTERM, a second Ctrl-C) arriving while the hidden
    folder is removed. Catches: the removal given up half-way (the folder stayed)."""
    rmtree = synth.shutil.rmtree
    interrupted = []

    def rmtree_once_interrupted(path, **kwargs):
        if not interrupted:
            interrupted.append(path)
            raise signals.Stopped(signal.SIGHUP)
        rmtree(path, **kwargs)

    def stop(_):
        raise signals.Stopped(signal.SIGTERM)

    monkeypatch.setattr(synth.shutil, "rmtree", rmtree_once_interrupted)
    with pytest.raises(signals.Stopped) as info:
        generate_dataset(tmp_path / "d", n_train=40, size_px=32, progress=stop)
    assert info.value.signum == signal.SIGHUP and interrupted
    assert not list(tmp_path.iterdir())


def test_an_error_in_a_worker_is_raised_in_the_main_process(tmp_path, monkeypatch):
    """Catches: an exception that does not survive pickling (an InputError) breaking the pipe
    instead of being reported."""
    render = synth._render_chunk

    def failing(job, split, start, stop):
        if start == 32:
            raise InputError("somewhere.json", "a bad value", 3)
        return render(job, split, start, stop)

    monkeypatch.setattr(synth, "_render_chunk", failing)
    with pytest.raises(HandUQError) as info:
        generate_dataset(tmp_path / "d", n_train=64, size_px=32, workers=2)
    assert str(info.value) == "somewhere.json: sample 3: a bad value"
    assert not list(tmp_path.iterdir())


def test_a_worker_that_dies_is_an_error_not_a_hang(tmp_path, monkeypatch):
    """Catches: a worker killed (the OOM killer, say) leaving the main process waiting or with
    a bare EOFError."""
    render = synth._render_chunk

    def dying(job, split, start, stop):
        if start == 32:
            os._exit(3)
        return render(job, split, start, stop)

    monkeypatch.setattr(synth, "_render_chunk", dying)
    with pytest.raises(HandUQError) as info:
        generate_dataset(tmp_path / "d", n_train=64, size_px=32, workers=2)
    assert str(info.value) == (
        "a rendering process ended before its samples were done (exit code 3)"
    )
    assert not list(tmp_path.iterdir())
