"""The tracked-dataset format: save/load round trip, train/eval split, resizing, and every loader error."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from avatarmav.core import geometry
from avatarmav.core.dataset import DATASET_FILE, TrackedDataset, load_dataset
from avatarmav.core.datasetschema import DatasetFile, Frame
from avatarmav.core.errors import AvatarMavError, DatasetError
from avatarmav.core.geometry import Intrinsics

# A non-square native resolution, so that width/height mix-ups show.
WIDTH, HEIGHT, EXPR_DIM = 8, 6, 3


def make_dataset(n: int = 4, width: int = WIDTH, height: int = HEIGHT, expr_dim: int = EXPR_DIM,
                 eval_fraction: float = 0.15, seed: int = 0, **kwargs) -> TrackedDataset:
    """A small dataset with random images and valid, distinct poses."""
    g = torch.Generator().manual_seed(seed)
    frontal = torch.tensor(geometry.FRONTAL_ROTATION)
    rotations = geometry.axis_angle_to_matrix(0.3 * torch.randn(n, 3, generator=g)) @ frontal
    return TrackedDataset(
        intrinsics=Intrinsics(fx=10.5, fy=11.25, cx=width / 2 + 0.25, cy=height / 2 - 0.5,
                              width=width, height=height),
        images=torch.randint(0, 256, (n, height, width, 4), generator=g, dtype=torch.uint8),
        rotations=rotations,
        translations=torch.randn(n, 3, generator=g) + torch.tensor([0.0, 0.0, 5.0]),
        scales=torch.rand(n, generator=g) + 0.5,
        expressions=torch.randn(n, expr_dim, generator=g),
        bbox_min=torch.tensor([-1.0, -1.25, -0.75]),
        bbox_max=torch.tensor([1.0, 1.5, 0.8]),
        eval_fraction=eval_fraction,
        **kwargs,
    )


def saved(tmp_path: Path, name: str = "ds", **kwargs) -> Path:
    root = tmp_path / name
    make_dataset(**kwargs).save(root)
    return root


def read_meta(root: Path) -> dict:
    return json.loads((root / DATASET_FILE).read_text())


def write_meta(root: Path, meta: dict) -> None:
    (root / DATASET_FILE).write_text(json.dumps(meta))


# ---------------------------------------------------------------------------------------------- round trip


def test_save_load_round_trip(tmp_path):
    extra = {"tracker": {"name": "my-tracker", "iterations": 300, "weights": [0.5, 2.0]}, "note": "take 2"}
    ds = make_dataset(n=5, eval_fraction=0.4, fps=29.97, extra=extra)
    ds.save(tmp_path / "ds")
    back = load_dataset(tmp_path / "ds", progress=False)

    assert back.images.dtype == torch.uint8
    assert back.images.shape == (5, HEIGHT, WIDTH, 4)
    assert torch.equal(back.images, ds.images)
    for name in ("rotations", "translations", "scales", "expressions", "bbox_min", "bbox_max"):
        a, b = getattr(back, name), getattr(ds, name)
        assert a.shape == b.shape, name
        assert a.dtype == torch.float32, name
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0, msg=name)
    assert back.intrinsics == ds.intrinsics
    assert back.eval_fraction == pytest.approx(0.4)
    assert back.fps == pytest.approx(29.97)
    assert back.extra == extra
    assert back.expression_dim == EXPR_DIM
    assert back.eval_indices == [3, 4]


def test_saved_layout(tmp_path):
    root = saved(tmp_path, n=3)
    meta = read_meta(root)
    assert meta["format"] == "avatarmav-tracked-dataset" and meta["version"] == 1
    assert [f["image"] for f in meta["frames"]] == ["frames/000000.png", "frames/000001.png", "frames/000002.png"]
    with Image.open(root / "frames/000001.png") as img:
        assert img.mode == "RGBA" and img.size == (WIDTH, HEIGHT)


def test_missing_optional_fields_take_defaults(tmp_path):
    root = saved(tmp_path, n=20)
    meta = read_meta(root)
    del meta["eval_fraction"], meta["fps"]
    write_meta(root, meta)
    ds = load_dataset(root, progress=False)
    assert ds.eval_fraction == pytest.approx(0.15)
    assert ds.fps == pytest.approx(25.0)
    assert ds.eval_indices == [17, 18, 19]


# ---------------------------------------------------------------------------------------------- split


@pytest.mark.parametrize(
    "n, fraction, n_eval",
    [(20, 0.15, 3), (10, 0.15, 2), (7, 0.15, 2), (2, 0.15, 1), (5, 0.0, 0), (1, 0.0, 0), (100, 0.14, 14),
     (50, 0.28, 14)],
)
def test_split_holds_out_a_tail(n, fraction, n_eval):
    ds = make_dataset(n=n, width=2, height=2, eval_fraction=fraction)
    assert ds.eval_indices == list(range(n - n_eval, n))
    assert ds.train_indices == list(range(n - n_eval))


def test_split_survives_loading(tmp_path):
    ds = load_dataset(saved(tmp_path, n=20), progress=False)
    assert ds.eval_indices == [17, 18, 19]
    assert ds.train_indices == list(range(17))


def test_single_frame_without_training_frame_is_rejected(tmp_path):
    with pytest.raises(DatasetError, match="1 frame.*no training frame"):
        load_dataset(saved(tmp_path, n=1, eval_fraction=0.15), progress=False)


def test_single_frame_without_eval_loads(tmp_path):
    ds = load_dataset(saved(tmp_path, n=1, eval_fraction=0.0), progress=False)
    assert ds.eval_indices == [] and ds.train_indices == [0]


# ---------------------------------------------------------------------------------------------- resizing


@pytest.mark.parametrize("width", [4, 2, 16])
def test_images_at_shape_dtype_and_cache(width):
    ds = make_dataset(n=3)
    height = round(width * HEIGHT / WIDTH)
    out = ds.images_at(width)
    assert out.shape == (3, height, width, 4)
    assert out.dtype == torch.uint8
    assert ds.images_at(width) is out
    assert ds.images.shape == (3, HEIGHT, WIDTH, 4)  # the native images are left alone


def test_images_at_native_width_is_the_images():
    ds = make_dataset(n=2)
    assert ds.images_at(WIDTH) is ds.images


@pytest.mark.parametrize("width", [4, 2, 16])
def test_uniform_colour_survives_resizing(width):
    ds = make_dataset(n=2)
    colour = torch.tensor([200, 17, 99, 255], dtype=torch.uint8)
    ds.images[:] = colour
    out = ds.images_at(width)
    assert torch.equal(out, colour.expand_as(out))


def test_downsizing_averages_whole_blocks():
    """8x6 -> 2x2 averages 4x3 blocks; a stripe in one column of four gives a quarter of its value."""
    ds = make_dataset(n=1)
    stripes = (torch.arange(WIDTH) % 4 == 0).to(torch.uint8) * 200
    ds.images[0] = stripes[None, :, None].expand(HEIGHT, WIDTH, 4)
    assert torch.equal(ds.images_at(2), torch.full((1, 2, 2, 4), 50, dtype=torch.uint8))


def test_intrinsics_at_scales_focal_and_centre():
    ds = make_dataset()
    intr = ds.intrinsics_at(4)
    assert (intr.width, intr.height) == (4, 3)
    assert intr.fx == pytest.approx(10.5 / 2)
    assert intr.cx == pytest.approx((WIDTH / 2 + 0.25) / 2)
    assert intr.fy == pytest.approx(11.25 / 2)
    assert intr.cy == pytest.approx((HEIGHT / 2 - 0.5) / 2)


# ---------------------------------------------------------------------------------------------- loader errors


def edit_meta(fn):
    """A corruption that loads dataset.json, lets ``fn(meta)`` change it, and writes it back."""

    def mutate(root: Path) -> None:
        meta = read_meta(root)
        fn(meta)
        write_meta(root, meta)

    return mutate


def set_frame(field_name, value, frame=1):
    return edit_meta(lambda m: m["frames"][frame].__setitem__(field_name, value))


def set_field(field_name, value):
    return edit_meta(lambda m: m.__setitem__(field_name, value))


def del_field(field_name):
    return edit_meta(lambda m: m.pop(field_name))


def write_bytes(name, data):
    return lambda root: (root / name).write_bytes(data)


def write_image(array):
    return lambda root: Image.fromarray(np.asarray(array, dtype=np.uint8)).save(root / "frames/000001.png")


FRONTAL = [list(r) for r in geometry.FRONTAL_ROTATION]
ERROR_CASES = {
    "invalid json": (write_bytes(DATASET_FILE, b'{"format": "avatarmav-tracked-dataset", '), "not valid JSON"),
    "json not an object": (write_bytes(DATASET_FILE, b"[1, 2]"), "must hold a JSON object"),
    "wrong format": (set_field("format", "nerface"), "'format' must be 'avatarmav-tracked-dataset'"),
    "no format": (del_field("format"), "'format' must be"),
    "unsupported version": (set_field("version", 2), "version 2 is not supported"),
    **{
        f"missing {key}": (del_field(key), f"required field '{key}' is missing")
        for key in ("width", "height", "camera", "bbox_min", "bbox_max", "expression_dim", "frames")
    },
    "zero width": (set_field("width", 0), "width and height must be whole numbers from 1 to 8192"),
    "float height": (set_field("height", 6.5), "width and height must be whole numbers"),
    "boolean height": (set_field("height", True), "width and height must be whole numbers"),
    "huge width": (set_field("width", 100000), "width and height must be whole numbers from 1 to 8192"),
    "camera not an object": (set_field("camera", [1, 2, 3, 4]), "'camera' must be an object"),
    "camera missing cy": (edit_meta(lambda m: m["camera"].pop("cy")), "camera.cy"),
    "negative focal": (edit_meta(lambda m: m["camera"].__setitem__("fx", -3.0)), "fx, fy must be positive"),
    "bbox equal on an axis": (set_field("bbox_max", [1.0, -1.25, 0.8]), "bbox_max must be larger than bbox_min"),
    "bbox swapped": (edit_meta(lambda m: m.update(bbox_min=m["bbox_max"], bbox_max=m["bbox_min"])),
                     "bbox_max must be larger than bbox_min"),
    "bbox wrong length": (set_field("bbox_min", [0.0, 0.0]), r"bbox_min has shape \[2\], expected \[3\]"),
    "expression_dim zero": (set_field("expression_dim", 0), "expression_dim must be a whole number from 1"),
    "focal length absurd": (edit_meta(lambda m: m["camera"].__setitem__("fx", 1e300)), "camera.fx contains NaN or inf"),
    "principal point text": (edit_meta(lambda m: m["camera"].__setitem__("cx", "4")), "camera.cx is not a number"),
    "bbox huge": (set_field("bbox_max", [1.0, 1.5, 1e5]), "bbox_max has a value beyond 10000"),
    "eval_fraction one": (set_field("eval_fraction", 1.0), r"eval_fraction must be in \[0, 1\)"),
    "eval_fraction negative": (set_field("eval_fraction", -0.1), r"eval_fraction must be in \[0, 1\)"),
    "fps not a number": (set_field("fps", "fast"), "fps is not a number"),
    "fps zero": (set_field("fps", 0), r"fps must be in \(0, 1000\]"),
    "empty frames": (set_field("frames", []), "'frames' must be a non-empty list"),
    "frames not a list": (set_field("frames", {"0": {}}), "'frames' must be a non-empty list"),
    "frame not an object": (edit_meta(lambda m: m["frames"].__setitem__(1, "frames/000001.png")),
                            "frame 1: must be an object"),
    **{
        f"frame missing {key}": (edit_meta(lambda m, key=key: m["frames"][1].pop(key)),
                                 f"frame 1: field '{key}' is missing")
        for key in ("image", "rotation", "translation", "scale", "expression")
    },
    "image name not a string": (set_frame("image", 3), "frame 1: 'image' must be a file name"),
    "image file missing": (lambda root: (root / "frames/000001.png").unlink(), r"frame 1: image file .* is missing"),
    "image corrupt": (write_bytes("frames/000001.png", b"\x89PNG\r\n\x1a\n this is not a png"),
                      "frame 1: cannot read image"),
    "image truncated": (lambda root: (root / "frames/000001.png").write_bytes(
        (root / "frames/000001.png").read_bytes()[:60]), "frame 1: cannot read image"),
    "image transposed size": (write_image(np.zeros((WIDTH, HEIGHT, 4))),
                              f"frame 1: image .* is {HEIGHT}x{WIDTH}, the dataset says {WIDTH}x{HEIGHT}"),
    "image without alpha": (write_image(np.zeros((HEIGHT, WIDTH, 3))), "frame 1: image .* has no alpha channel"),
    "rotation scaled": (set_frame("rotation", (2.0 * np.array(FRONTAL)).tolist()),
                        r"frame 1: rotation is not a rotation matrix"),
    "rotation reflected": (set_frame("rotation", [[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]]),
                           r"frame 1: rotation is not a rotation matrix"),
    "rotation sheared": (set_frame("rotation", [[1.0, 0.1, 0], [0, -1.0, 0], [0, 0, -1.0]]),
                         r"frame 1: rotation is not a rotation matrix"),
    "rotation wrong shape": (set_frame("rotation", [[1.0, 0], [0, -1.0], [0, 0]]),
                             r"frame 1: rotation has shape \[3, 2\], expected \[3, 3\]"),
    "rotation ragged": (set_frame("rotation", [[1.0, 0, 0], [0, -1.0], [0, 0, -1.0]]),
                        "frame 1: rotation is not a list of numbers"),
    "rotation nan": (set_frame("rotation", [[math.nan, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]),
                     "frame 1: rotation contains NaN or infinity"),
    "translation nan": (set_frame("translation", [0.0, math.nan, 5.0]), "frame 1: translation contains NaN or infinity"),
    "translation text": (set_frame("translation", ["a", "b", "c"]), "frame 1: translation is not a list of numbers"),
    "translation wrong length": (set_frame("translation", [0.0, 5.0]),
                                 r"frame 1: translation has shape \[2\], expected \[3\]"),
    "scale zero": (set_frame("scale", 0.0), "frame 1: scale must be positive"),
    "scale negative": (set_frame("scale", -1.5), "frame 1: scale must be positive"),
    "scale inf": (set_frame("scale", math.inf), "frame 1: scale contains NaN or infinity"),
    "scale text": (set_frame("scale", "2"), "frame 1: scale is not a number"),
    "scale boolean": (set_frame("scale", True), "frame 1: scale is not a number"),
    "scale absurd": (set_frame("scale", 1e5), "frame 1: scale has a value beyond 10000"),
    "translation behind the camera": (set_frame("translation", [0.0, 0.0, -5.0]),
                                      "frame 1: translation z is -5: the head must be in front of the camera"),
    "translation far away": (set_frame("translation", [0.0, 1e6, 5.0]), "frame 1: translation has a value beyond"),
    "image outside the folder": (set_frame("image", "../outside.png"), "must be a path inside the dataset folder"),
    "image absolute": (set_frame("image", "/etc/passwd"), "must be a path inside the dataset folder"),
    "expression inf": (set_frame("expression", [0.0, math.inf, 1.0]), "frame 1: expression contains NaN or infinity"),
    # finite in float64, infinite in the float32 training computes in
    "expression 1e300": (set_frame("expression", [0.0, 1e300, 1.0]), "frame 1: expression contains NaN or infinity"),
    "expression beyond the limit": (set_frame("expression", [0.0, 250.0, 1.0]),
                                    "frame 1: expression has a value beyond 100 in magnitude"),
    "expression with a null": (set_frame("expression", [0.0, None, 1.0]), "frame 1: expression is not a list"),
    "expression too short": (set_frame("expression", [0.0, 1.0]),
                             "frame 1: expression has 2 coefficients but expression_dim is 3"),
    "expression too long": (set_frame("expression", [0.0, 1.0, 2.0, 3.0]),
                            "frame 1: expression has 4 coefficients but expression_dim is 3"),
    "expression_dim mismatch": (set_field("expression_dim", 5),
                                "frame 0: expression has 3 coefficients but expression_dim is 5"),
    "expression not a list": (set_frame("expression", 1.0), "frame 1: expression"),
}


@pytest.mark.parametrize("corrupt, message", list(ERROR_CASES.values()), ids=list(ERROR_CASES))
def test_loader_rejects(tmp_path, corrupt, message):
    root = saved(tmp_path, n=3, eval_fraction=0.0)
    load_dataset(root, progress=False)  # valid before the corruption
    corrupt(root)
    with pytest.raises(DatasetError, match=message):
        load_dataset(root, progress=False)


@pytest.mark.parametrize("change, message", [
    (lambda ds: ds.translations.__setitem__((1, 2), -5.0), "frame 1: translation z is -5: the head must be in front"),
    (lambda ds: ds.rotations.__setitem__(2, 2 * ds.rotations[2]), "frame 2: rotation is not a rotation matrix"),
    (lambda ds: ds.expressions.__setitem__((0, 1), math.nan), "frame 0: expression contains NaN or infinity"),
    (lambda ds: setattr(ds, "fps", 0.0), r"fps must be in \(0, 1000\]"),
])
def test_the_writer_refuses_what_the_reader_would(tmp_path, change, message):
    dataset = make_dataset(n=4)
    change(dataset)
    with pytest.raises(DatasetError, match=f"the dataset.json to write: {message}"):
        dataset.save(tmp_path / "ds")
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_the_schema_holds_the_documented_fields():
    """docs/dataset-format.md's tables name exactly the schema's fields (the file's and a frame's)."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "dataset-format.md").read_text()
    top, frame = doc.split("## dataset.json")[1].split("Each entry of `frames`")
    frame = frame.split("The pose maps")[0]

    def documented(section: str) -> set[str]:
        rows = [line.split("|")[1] for line in section.splitlines() if line.startswith("| `")]
        return {name for row in rows for name in re.findall(r"`(\w+)`", row)}

    assert documented(top) == set(DatasetFile.model_fields)
    assert documented(frame) == set(Frame.model_fields)
    assert DatasetFile.model_config["extra"] == "allow" and Frame.model_config["strict"]


def test_loader_rejects_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nowhere", progress=False)


def test_loader_rejects_a_file(tmp_path):
    path = tmp_path / "dataset.json"
    path.write_text("{}")
    with pytest.raises(DatasetError, match="is not a folder"):
        load_dataset(path, progress=False)


def test_loader_rejects_folder_without_dataset_json(tmp_path):
    root = saved(tmp_path)
    (root / DATASET_FILE).unlink()
    with pytest.raises(DatasetError, match="dataset.json is missing"):
        load_dataset(root, progress=False)


def test_loader_accepts_rgb_png_with_transparency_key(tmp_path):
    """An RGB or palette PNG with a tRNS chunk does carry a matte; it is accepted and expanded to RGBA."""
    root = saved(tmp_path, n=2, eval_fraction=0.0)
    rgb = np.full((HEIGHT, WIDTH, 3), 255, dtype=np.uint8)
    rgb[2, 3] = (10, 20, 30)
    Image.fromarray(rgb).save(root / "frames/000001.png", transparency=(255, 255, 255))
    ds = load_dataset(root, progress=False)
    assert ds.images[1, 0, 0].tolist() == [255, 255, 255, 0]
    assert ds.images[1, 2, 3].tolist() == [10, 20, 30, 255]


# ---------------------------------------------------------------------------------------------- saving


def hidden_entries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_save_refuses_existing_folder(tmp_path):
    root = saved(tmp_path, n=2)
    before = read_meta(root)
    with pytest.raises(AvatarMavError, match="already exists"):
        make_dataset(n=3, seed=1).save(root)
    assert read_meta(root) == before
    assert hidden_entries(tmp_path) == []


def test_save_overwrite_replaces_folder(tmp_path):
    root = saved(tmp_path, n=3)
    new = make_dataset(n=2, seed=1)
    new.save(root, overwrite=True)
    back = load_dataset(root, progress=False)
    assert torch.equal(back.images, new.images)
    assert sorted(p.name for p in (root / "frames").iterdir()) == ["000000.png", "000001.png"]
    assert hidden_entries(tmp_path) == []


def test_save_overwrite_keeps_a_folder_with_files_it_did_not_make(tmp_path):
    root = saved(tmp_path, n=3)
    (root / "notes.txt").write_text("mine")
    before = read_meta(root)
    with pytest.raises(AvatarMavError, match=r"holds files avatarmav did not make \(notes.txt\)"):
        make_dataset(n=2, seed=1).save(root, overwrite=True)
    assert read_meta(root) == before and (root / "notes.txt").read_text() == "mine"
    assert hidden_entries(tmp_path) == []


def fail_on_second_image(monkeypatch):
    original = Image.Image.save
    calls = []

    def save(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise OSError("disk full (simulated)")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Image.Image, "save", save)
    return calls


def test_failed_save_leaves_nothing_behind(tmp_path, monkeypatch):
    parent = tmp_path / "out"
    parent.mkdir()
    calls = fail_on_second_image(monkeypatch)
    with pytest.raises(OSError, match="disk full"):
        make_dataset(n=4).save(parent / "ds")
    assert 2 <= len(calls) <= 4  # it failed mid-way (frames are written in parallel)
    assert list(parent.iterdir()) == []


def test_failed_overwrite_keeps_the_old_dataset(tmp_path, monkeypatch):
    old = make_dataset(n=3)
    old.save(tmp_path / "ds")
    fail_on_second_image(monkeypatch)
    with pytest.raises(OSError, match="disk full"):
        make_dataset(n=4, seed=1).save(tmp_path / "ds", overwrite=True)
    monkeypatch.undo()
    assert hidden_entries(tmp_path) == []
    back = load_dataset(tmp_path / "ds", progress=False)
    assert torch.equal(back.images, old.images)


def test_focus_boxes_round_trip_and_are_checked(tmp_path):
    boxes = torch.tensor([[[1.0, 1.0, 3.0, 2.5], [4.0, 1.0, 6.5, 2.0]]]).expand(4, 2, 4).clone()
    make_dataset(n=4, focus_boxes=boxes).save(tmp_path / "d")
    loaded = load_dataset(tmp_path / "d", progress=False)
    assert torch.equal(loaded.focus_boxes, boxes)
    make_dataset(n=4).save(tmp_path / "plain")
    assert load_dataset(tmp_path / "plain", progress=False).focus_boxes is None  # drawn uniformly then
    meta = json.loads((tmp_path / "d" / DATASET_FILE).read_text())
    for change, message in (
        (lambda m: m["frames"][1].pop("focus"), "for every frame or for none"),
        (lambda m: m["frames"][2]["focus"].pop(), "must hold 2 boxes"),
        (lambda m: m["frames"][0]["focus"][0].__setitem__(2, WIDTH + 1), "within the 8x6 frame"),
        (lambda m: m["frames"][0]["focus"][1].__setitem__(0, 7.0), "within the 8x6 frame"),  # u0 > u1
        (lambda m: m["frames"][3].__setitem__("focus", "eyes"), "must hold 2 boxes"),
    ):
        broken = json.loads(json.dumps(meta))
        change(broken)
        (tmp_path / "d" / DATASET_FILE).write_text(json.dumps(broken))
        with pytest.raises(DatasetError, match=message):
            load_dataset(tmp_path / "d", progress=False)


def test_the_observed_part_round_trips_and_is_checked(tmp_path):
    """``observed``: where a padded head crop saw the video, in native pixels; at a training width the whole
    pixels within it."""
    make_dataset(n=4, observed=(1.5, 0.0, 8.0, 4.25)).save(tmp_path / "d")
    loaded = load_dataset(tmp_path / "d", progress=False)
    assert loaded.observed == (1.5, 0.0, 8.0, 4.25) and loaded.observed_at(WIDTH) == (2, 0, 8, 4)
    assert load_dataset(tmp_path / "d", progress=False).observed_at(4) == (1, 0, 4, 2)  # the 4x3 training size
    make_dataset(n=4).save(tmp_path / "plain")
    plain = load_dataset(tmp_path / "plain", progress=False)
    assert plain.observed is None and plain.observed_at(WIDTH) == (0, 0, WIDTH, 6)
    meta = json.loads((tmp_path / "d" / DATASET_FILE).read_text())
    for observed in ([0, 0, WIDTH + 1, 6], [3, 0, 3, 6], [0, 0, 4], "all"):
        (tmp_path / "d" / DATASET_FILE).write_text(json.dumps({**meta, "observed": observed}))
        with pytest.raises(DatasetError, match="observed"):
            load_dataset(tmp_path / "d", progress=False)


def test_focus_boxes_surround_the_eyes_and_mouth_landmarks():
    from avatarmav.core.dataset import EYE_MARGIN, EYE_POINTS, LIP_POINTS, MOUTH_MARGIN, focus_boxes

    landmarks = np.full((2, 478, 3), 50.0)
    landmarks[:, list(EYE_POINTS[0]), :2] = np.linspace([10.0, 20.0], [30.0, 30.0], len(EYE_POINTS[0]))
    landmarks[:, list(LIP_POINTS), :2] = np.linspace([20.0, 80.0], [60.0, 99.0], len(LIP_POINTS))
    boxes = focus_boxes(landmarks, 100, 100)
    assert boxes.shape == (2, 3, 4)
    for part, points, margin in ((0, EYE_POINTS[0], EYE_MARGIN), (2, LIP_POINTS, MOUTH_MARGIN)):
        lo, hi = landmarks[1, list(points), :2].min(0), landmarks[1, list(points), :2].max(0)
        pad = margin * (hi[0] - lo[0])  # a share of the part's width, on every side, within the image
        expected = [max(lo[0] - pad, 0), max(lo[1] - pad, 0), min(hi[0] + pad, 100), min(hi[1] + pad, 100)]
        assert boxes[1, part].tolist() == pytest.approx(expected)
