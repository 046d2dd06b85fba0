"""A trained tiny run: the same densities and metrics as the hyperpose command."""

import json

import numpy as np
import pytest

import hyperpose
from conftest import run, write_png


def test_predict_matches_predict_density_out(tiny, tmp_path):
    model = hyperpose.Model.load(tiny["run"])
    assert model.image_size == 32 and model.config["image_size"] == 32
    image = tiny["data"] / tiny["annotations"][0]["image"]
    out = tmp_path / "density.npy"
    run("predict", "--checkpoint", tiny["run"], "--grid-level", "2", "--density-out", out, image)
    ref = np.load(out)
    ours = model.predict(str(image), level=2)
    assert ours.shape == ref.shape == (hyperpose.grid_size(2),) and ours.dtype == np.float32
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_arrays_paths_and_batches_agree(tiny):
    model = hyperpose.Model.load(tiny["run"])
    paths = [tiny["data"] / a["image"] for a in tiny["annotations"] if a["split"] == "test"]
    batch = model.predict(paths, level=1)
    assert batch.shape == (len(paths), 576)
    grid = hyperpose.grid(1)
    at = model.log_density(paths[0], grid[[3, 100, 400]], level=1)
    np.testing.assert_allclose(at, batch[0, [3, 100, 400]], atol=1e-4)
    modes = model.modes(paths, k=3, level=1, min_separation_deg=20)
    assert len(modes) == len(paths)
    m0 = modes[0]
    assert m0["rotations"].shape == (3, 3, 3) and m0["index"][0] == batch[0].argmax()
    np.testing.assert_allclose(m0["log_density"][0], batch[0].max(), atol=1e-4)
    assert np.all(np.diff(m0["log_density"]) <= 0)


def test_uint8_arrays_give_the_files_densities(tiny, tmp_path):
    model = hyperpose.Model.load(tiny["run"])
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, size=(2, 40, 50, 3), dtype=np.uint8)
    batch = model.predict(pixels, level=0)
    assert batch.shape == (2, 72)
    png = tmp_path / "pixels.png"
    write_png(png, pixels[1])
    np.testing.assert_allclose(model.predict(png, level=0), batch[1], atol=1e-6)
    np.testing.assert_allclose(model.predict(pixels[1], level=0), batch[1], atol=1e-6)
    # A non-contiguous view is read in logical order.
    flipped = pixels[:, ::-1]
    np.testing.assert_allclose(model.predict(flipped, level=0)[0], model.predict(np.ascontiguousarray(flipped[0]), level=0))
    # A box crops as training crops boxed objects.
    boxed = model.predict(pixels[0], level=0, bbox=[5, 5, 30, 35])
    assert not np.allclose(boxed, batch[0])


def test_metrics_of_predictions_match_hyperpose_eval(tiny, tmp_path):
    out = tmp_path / "eval.json"
    run("eval", "--quiet", "--checkpoint", tiny["run"], "--data", tiny["data"], "--grid-level", "2",
        "--likelihood", "nearest-grid", "--out", out)
    report = json.loads(out.read_text())
    (cls,) = report["per_class"].values()
    model = hyperpose.Model.load(tiny["run"])
    test = [a for a in tiny["annotations"] if a["split"] == "test"]
    log_density = model.predict([tiny["data"] / a["image"] for a in test], level=2)
    cube = hyperpose.symmetry_group("cube")
    annotations = [np.array(a["rotation"]["matrix"]).reshape(3, 3) @ cube for a in test]
    ours = hyperpose.evaluate(log_density, annotations)
    assert ours["count"] == cls["count"] == len(test)
    for key in ("log_likelihood", "spread_deg", "acc15", "acc30", "median_deg"):
        assert ours[key] == pytest.approx(cls[key], abs=1e-6), key


def test_bad_input_raises_clear_errors(tiny, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        hyperpose.Model.load(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="has no state.json"):
        hyperpose.Model.load(tmp_path)
    with pytest.raises(ValueError, match="unknown device"):
        hyperpose.Model.load(tiny["run"], device="tpu")
    model = hyperpose.Model.load(tiny["run"])
    with pytest.raises(ValueError, match="expected uint8"):
        model.predict(np.zeros((32, 32, 3), dtype=np.float32))
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        model.predict(np.zeros((32, 32), dtype=np.uint8))
    with pytest.raises(FileNotFoundError, match="missing.png"):
        model.predict([tmp_path / "missing.png"])
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="garbage.png"):
        model.predict(garbage)
    with pytest.raises(ValueError, match="bbox"):
        model.predict(np.zeros((20, 20, 3), dtype=np.uint8), bbox=[0, 0, 50, 10])
    with pytest.raises(ValueError, match="grid level 8"):
        model.predict(np.zeros((20, 20, 3), dtype=np.uint8), level=8)
    with pytest.raises(ValueError, match="is not a rotation"):
        model.log_density(np.zeros((20, 20, 3), dtype=np.uint8), np.ones((2, 3, 3)))


def test_samples_are_predicts_and_fast_modes_find_the_grids(tiny, tmp_path):
    model = hyperpose.Model.load(tiny["run"])
    image = tiny["data"] / tiny["annotations"][0]["image"]
    out = tmp_path / "samples.npy"
    run("predict", "--checkpoint", tiny["run"], "--grid-level", "2", "--samples", "50", "--seed", "9",
        "--samples-out", out, image)
    ours = model.sample(str(image), 50, seed=9, level=2)
    assert ours.shape == (50, 3, 3) and ours.dtype == np.float64
    np.testing.assert_allclose(ours, np.load(out), atol=1e-12)
    # Proper rotations, not grid points.
    np.testing.assert_allclose(np.linalg.det(ours), 1.0, atol=1e-9)
    grid = hyperpose.grid(2)
    assert not any(np.abs(grid - s).max(axis=(1, 2)).min() < 1e-9 for s in ours[:5])
    assert model.sample([image, image], 4, level=1).shape == (2, 4, 3, 3)
    fast = model.sample(str(image), 20, level=4, fast=True)
    assert fast.shape == (20, 3, 3)
    full = model.modes(str(image), k=1, level=4)
    coarse = model.modes(str(image), k=1, level=4, fast=True)
    assert coarse["index"][0] == full["index"][0]
    with pytest.raises(ValueError, match="7"):
        model.modes(str(image), level=8, fast=True)


def test_turned_views_match_the_command_and_need_a_run_trained_with_turns(tiny, tmp_path):
    image = tiny["data"] / tiny["annotations"][0]["image"]
    with pytest.raises(ValueError, match="without in-plane turns"):
        hyperpose.Model.load(tiny["run"]).predict(str(image), level=1, turned_views=3)
    cfg = tmp_path / "turned.toml"
    cfg.write_text(
        'iterations = 3\nbatch_size = 2\nimage_size = 32\nqueries = 8\nwarmup = 1\ncheckpoint_every = 0\n'
        'shapes = ["cube"]\nin_plane_rotation = "uniform:60"\n[model.head]\nkind = "hyper"\nhidden = 8\n'
    )
    run("train", "--quiet", "--config", cfg, "--out", tmp_path / "run")
    model = hyperpose.Model.load(tmp_path / "run")
    out = tmp_path / "density.npy"
    run("predict", "--checkpoint", tmp_path / "run", "--grid-level", "2", "--turned-views", "3", "--density-out", out, image)
    ref = np.load(out)
    ours = model.predict(str(image), level=2, turned_views=3)
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    assert np.abs(ours - model.predict(str(image), level=2)).max() > 1e-6
    # The same averaged density at chosen rotations: the grid's own points give its values.
    rotations = hyperpose.grid(2)[:50]
    at = model.log_density(str(image), rotations, level=2, turned_views=3)
    np.testing.assert_allclose(at, ours[:50], atol=2e-3)
