"""exg-otsu on real ground (fieldeval issue 9): no boxes without vegetation, Eq 3 on the
ground through the camera model, no merge across soil; bad frames skipped and counted."""

from __future__ import annotations

import importlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from fieldeval import geometry
from fieldeval.config import DEFAULTS
from fieldeval.detection import exg as E
from fieldeval.frames.detector import make_detector
from fieldeval.logs import decode as F
from fieldeval.sections import Detect, Pipeline

D = importlib.import_module("fieldeval.stages.detect")   # the module (the package exports the stage)

SOIL_BGR = (70, 100, 140)
LEAF_BGR = (60, 200, 90)


def downward(fx: float = 533.33, height_m: float = 0.8, w: int = 320, h: int = 240):
    """ToGround of a downward pinhole camera for a w x h image (pixel edges in)."""
    K = geometry.intrinsic_matrix(fx, fx, (w - 1) / 2, (h - 1) / 2)
    R, C = geometry.camera_rotation(0.0), geometry.camera_centre(height_m)
    return lambda u, v: geometry.pixel_to_ground(np.asarray(u) - 0.5, np.asarray(v) - 0.5, K, R, C)


def detector(to_ground, **over):
    return make_detector(Detect(detector="exg-otsu", **over), 1.0, to_ground)


def noisy_soil(seed: int, exg_offset: float = 0.0, sigma: float = 7.0, w: int = 320, h: int = 240) -> np.ndarray:
    """Soil whose G channel carries Gaussian noise (ExG noise of about 2 sigma = 15) and a
    cast that shifts ExG by ``exg_offset``."""
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.float64)
    img[:] = SOIL_BGR
    img[..., 1] += exg_offset / 2 + rng.normal(0, sigma, (h, w))
    img[..., 0] += rng.normal(0, 4, (h, w))
    img[..., 2] += rng.normal(0, 4, (h, w))
    return np.clip(img, 0, 255).astype(np.uint8)


def test_otsu_split_matches_a_hand_computation():
    # two populations: 75 % at ExG 0, 25 % at ExG 100 -> threshold between, means 0 / 100
    exg = np.array([0] * 300 + [100] * 100, np.int16)
    s = E.otsu_split(exg)
    assert 0 <= s.threshold < 100
    assert s.soil_mean == pytest.approx(0.0) and s.veg_mean == pytest.approx(100.0)
    assert s.veg_fraction == pytest.approx(0.25) and s.eta == pytest.approx(1.0)
    # one Gaussian population: Otsu halves it near the mean; the class means are
    # 2 sigma sqrt(2/pi) = 1.6 sigma apart and eta = 2/pi
    g = np.round(np.random.default_rng(0).normal(0, 10, 200_000)).astype(np.int16)
    s = E.otsu_split(g)
    assert s.contrast == pytest.approx(20 * np.sqrt(2 / np.pi), rel=0.03)
    assert s.eta == pytest.approx(2 / np.pi, abs=0.01)
    assert E.vegetation_split(g, min_contrast_exg=30, max_vegetation_fraction=0.7) is None


@pytest.mark.parametrize("offset", [0.0, 25.0, 40.0])
def test_bare_noisy_soil_gives_no_boxes(offset):
    img = noisy_soil(1, exg_offset=offset)
    exg = E.excess_green_signed(img)
    # the old floor fails here: many soil pixels above ExG 20 with a cast
    if offset >= 25:
        assert (exg > 20).mean() > 0.2
        old = E.otsu_mask(E.excess_green(img), 20)
        assert (old > 0).mean() > 0.1
    assert len(detector(downward())(img)) == 0


def test_a_plant_on_the_same_noisy_soil_is_found():
    img = noisy_soil(2, exg_offset=25.0)
    cv2.circle(img, (160, 120), 20, LEAF_BGR, -1)      # 6 cm plant at 1.5 mm/px
    out = detector(downward())(img)
    assert len(out) == 1
    np.testing.assert_allclose(out[0, :4], [140, 100, 181, 141], atol=2)


def test_a_small_plant_in_a_large_frame_is_found():
    """A 1 % vegetation fraction: Otsu's eta is low, the contrast is not."""
    img = noisy_soil(3, w=640, h=480)
    cv2.circle(img, (300, 200), 30, LEAF_BGR, -1)
    s = E.otsu_split(E.excess_green_signed(img))
    assert s.veg_fraction < 0.02 and s.contrast > 60
    assert len(detector(downward(w=640, h=480, fx=1066.67))(img)) == 1


def two_discs(gap_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Two 20 px discs side by side with ``gap_px`` of soil between their edges."""
    img = np.full((240, 320, 3), SOIL_BGR, np.uint8)
    cx0 = 120
    cx1 = cx0 + 20 + gap_px + 20
    cv2.circle(img, (cx0, 120), 20, LEAF_BGR, -1)
    cv2.circle(img, (cx1, 120), 20, LEAF_BGR, -1)
    return img, np.array([cx0, cx1], float)


@pytest.mark.parametrize("fx,height_m", [(533.33, 0.8), (266.67, 0.8), (533.33, 1.6)])
def test_merge_follows_ground_distance_not_pixels(fx, height_m):
    """Centres 44 px apart: 6.6 cm on the ground at 1.5 mm/px, 13.2 cm at 3 mm/px. A merge
    distance of 10 cm merges them at the first scale only; the union box of two touching
    discs is 79 % leaf, so the fill guard does not interfere."""
    img, _ = two_discs(4)
    m_per_px = height_m / fx
    centre_gap_m = 44 * m_per_px
    out = detector(downward(fx, height_m), merge_distance_m=0.10, merge_min_fill=0.5)(img)
    assert len(out) == (1 if centre_gap_m < 0.10 else 2)


def test_union_that_is_mostly_soil_is_not_merged():
    """Two discs on a diagonal: centres 3.8 cm apart on the ground (below the merge distance)
    but their union box is 61 % soil."""
    img = np.full((240, 320, 3), SOIL_BGR, np.uint8)
    cv2.circle(img, (140, 100), 10, LEAF_BGR, -1)
    cv2.circle(img, (158, 118), 10, LEAF_BGR, -1)
    union_fill = 2 * np.pi * 10 ** 2 / (39 * 39)
    assert union_fill < 0.5
    to_ground = downward()
    assert len(detector(to_ground, merge_distance_m=0.05, merge_min_fill=0.5)(img)) == 2
    assert len(detector(to_ground, merge_distance_m=0.05, merge_min_fill=0.3)(img)) == 1


def test_tilted_camera_scale_changes_with_the_row():
    """Under a camera tilted forward, far rows (top) cover more ground per pixel: the same
    pixel spacing merges near the bottom and not near the top."""
    K = geometry.intrinsic_matrix(533.33, 533.33, 159.5, 119.5)
    R, C = geometry.camera_rotation(np.radians(30.0)), geometry.camera_centre(0.8)

    def to_ground(u, v):
        return geometry.pixel_to_ground(np.asarray(u) - 0.5, np.asarray(v) - 0.5, K, R, C)
    boxes_top = np.array([[100, 10, 140, 30, 800], [150, 10, 190, 30, 800]], float)
    boxes_bottom = boxes_top + [0, 200, 0, 200, 0]
    full = np.ones((241, 321), np.int32).cumsum(0).cumsum(1)   # integral of an all-ones mask
    full = np.pad(full, ((1, 0), (1, 0)))[:241, :321]
    gx, gy = to_ground(np.array([120, 170, 120, 170]), np.array([20, 20, 220, 220]))
    d_top, d_bottom = np.hypot(gx[0] - gx[1], gy[0] - gy[1]), np.hypot(gx[2] - gx[3], gy[2] - gy[3])
    assert d_top > d_bottom * 1.2
    limit = (d_top + d_bottom) / 2
    assert len(E.merge_on_ground(boxes_top, to_ground, limit, full, 0.0)) == 2
    assert len(E.merge_on_ground(boxes_bottom, to_ground, limit, full, 0.0)) == 1


# --------------------------------------------------------------------------------------
# frames


def jpeg(img: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", img)[1].tobytes()


def forge_size(data: bytes, w: int, h: int) -> bytes:
    """The JPEG with its SOF0 frame header claiming w x h."""
    b = bytearray(data)
    i = b.index(b"\xff\xc0")
    b[i + 5:i + 9] = h.to_bytes(2, "big") + w.to_bytes(2, "big")
    return bytes(b)


def test_header_sizes_are_read_without_decoding():
    img = np.full((240, 320, 3), SOIL_BGR, np.uint8)
    assert F.jpeg_size(jpeg(img)) == (320, 240)
    assert F.png_size(cv2.imencode(".png", img)[1].tobytes()) == (320, 240)
    assert F.jpeg_size(forge_size(jpeg(img), 65000, 65000)) == (65000, 65000)
    assert F.jpeg_size(b"not a jpeg") is None and F.jpeg_size(b"\xff\xd8\xff") is None


def run_stage(tmp_path: Path, payloads: list[bytes], **detect_over) -> dict:
    """The real detect stage over a real MCAP log holding ``payloads`` as CompressedImage
    frames (stamps 10 ms apart, so no frame is dropped for its stamp)."""
    from fieldeval.logs.reader import open_log
    from fieldeval.logs.writer import McapLogWriter, header

    t0 = 1_700_000_000 * 10**9
    path = tmp_path / "frames.mcap"
    with McapLogWriter(path) as w:
        for i, data in enumerate(payloads):
            t = t0 + i * 10_000_000
            w.write("/camera/image/compressed", "sensor_msgs/msg/CompressedImage",
                    {"header": header(t, "camera"), "format": "jpeg", "data": data}, t)
    cfg = Pipeline.from_dict({"topics": {"frames": "/camera/image/compressed", "camera_info": "/camera/camera_info"},
                              "rig": {**DEFAULTS["rig"], "camera_height_m": 0.8, "camera_tilt_deg": 0.0},
                              "localize": {"camera_model": "pinhole"},
                              "detect": {**DEFAULTS["detect"], **detect_over}})
    ci = {"fx": 533.33, "fy": 533.33, "cx": 159.5, "cy": 119.5, "width": 320, "height": 240}
    with open_log(path) as log:
        return D.detect.func({"camera_info": ci}, log, cfg)


def test_bad_frames_are_skipped_and_counted(tmp_path):
    plant = np.full((240, 320, 3), SOIL_BGR, np.uint8)
    cv2.circle(plant, (160, 120), 20, LEAF_BGR, -1)
    good = jpeg(plant)
    big = np.zeros((9000, 12000, 3), np.uint8)    # a real 12000 x 9000 frame: oversized
    payloads = [good, forge_size(good, 65000, 65000), good[: len(good) // 3], b"", b"\x00garbage",
                jpeg(big), good]
    out = run_stage(tmp_path, payloads)
    status = out["frames"]["status"].tolist()
    assert status[0] == status[-1] == "ok"
    assert status[1] == "oversized" and status[5] == "oversized"
    assert status[3] == status[4] == "undecodable"
    assert status[2] in ("ok", "undecodable")         # libjpeg fills a truncated scan with grey
    assert out["frames"]["n_detections"].tolist()[0] == 1
    assert set(out["detections"]["frame_index"]) <= {0, 2, 6}


def test_reduction_is_chosen_per_frame_from_its_own_header(tmp_path):
    small = np.full((240, 320, 3), SOIL_BGR, np.uint8)
    cv2.circle(small, (160, 120), 20, LEAF_BGR, -1)
    large = cv2.resize(small, (1280, 960), interpolation=cv2.INTER_NEAREST)
    out = run_stage(tmp_path, [jpeg(large), jpeg(small)])
    f = out["frames"]
    assert f["width_px"].tolist() == [1280, 320] and f["status"].tolist() == ["ok", "ok"]
    det = out["detections"]
    assert len(det) == 2
    # the same plant in both: the large frame's box is 4x the small one's (full-res px)
    a = det.iloc[0][["x_min_px", "y_min_px", "x_max_px", "y_max_px"]].to_numpy(float)
    b = det.iloc[1][["x_min_px", "y_min_px", "x_max_px", "y_max_px"]].to_numpy(float)
    np.testing.assert_allclose((a + 0.5) / 4, b + 0.5, atol=1.5)


# --------------------------------------------------------------------------------------
# real photos


def test_real_bare_soil_gives_no_boxes_and_plants_are_found(aral_tobacco):
    data = aral_tobacco
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import classical_real_ground as bench

    crops = bench.bare_crops(data)
    assert len(crops) >= 30
    det = detector(bench.camera_ground(2 * bench.FX, 79.5, 59.5))
    with_box = sum(1 for c in crops if len(det(c)))
    with_box_cast = sum(1 for c in crops if len(det(bench.cast(c))))
    old = bench.before_detector()
    assert with_box <= 0.05 * len(crops) and with_box_cast <= 0.05 * len(crops)
    assert sum(1 for c in crops if len(old(bench.cast(c)))) > 0.5 * len(crops)
    photos = bench.load_photos(data)[::8]
    r = bench.score(detector(bench.camera_ground(bench.FX, bench.CX, bench.CY)), photos)
    assert r["recall"] >= 0.6
