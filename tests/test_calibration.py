"""Calibration: the SDK's per-mode intrinsics, its own transformation references, round trips."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capture.calibration import COLOR_RESOLUTIONS, DEPTH_MODES, Calibration, kinect_like_calibration

# The Azure Kinect SDK's unit-test calibration, tests/UnitTests/utcommon/inc/ut_calibration_data.h
# (github.com/microsoft/Azure-Kinect-Sensor-SDK, MIT); its colour camera is stored for a
# 16:9 sensor (3840x2160), the legacy layout the SDK maps onto 4096x3072 first.
SDK_DEPTH = [0.50218582153320313, 0.50179535150527954, 0.49281969666481018, 0.49292713403701782,
             0.58251643180847168, 0.0061361165717244148, -0.0013186802389100194, 0.92561346292495728,
             0.12568977475166321, -0.0065302476286888123, 0, 0, -0.000020833556845900603, -0.00012877916742581874]
SDK_COLOR = [0.49626153707504272, 0.50453948974609375, 0.48109495639801025, 0.85502892732620239,
             -1.05756676197052, -1.3993426561355591, 1.7508856058120728, -1.1485179662704468,
             -1.1924415826797485, 1.6220585107803345, 0, 0, -0.000012259531104064081, 0.00069101608823984861]
SDK_R = [0.99999475479125977, 0.000089527980890125036, -0.0032330064568668604, 0.0001289974752580747,
         0.99771732091903687, 0.0675286054611206, 0.00323167210444808, -0.067528672516345978, 0.99771207571029663]
SDK_T = [-0.031942266970872879, -0.0024762286338955164, 0.0036488529294729233]

# The SDK's mode table, src/transformation/mode_specific_calibration.c: mode → (binned
# resolution, crop offset, output size). Typed here from the SDK, not from capture.calibration.
SDK_DEPTH_TABLE = {
    "NFOV_2X2BINNED": ((512, 512), (96, 90), (320, 288)),
    "NFOV_UNBINNED": ((1024, 1024), (192, 180), (640, 576)),
    "WFOV_2X2BINNED": ((512, 512), (0, 0), (512, 512)),
    "WFOV_UNBINNED": ((1024, 1024), (0, 0), (1024, 1024)),
    "PASSIVE_IR": ((1024, 1024), (0, 0), (1024, 1024)),
}
SDK_COLOR_TABLE = {
    "720P": ((1280, 960), (0, 120), (1280, 720)),
    "1080P": ((1920, 1440), (0, 180), (1920, 1080)),
    "1440P": ((2560, 1920), (0, 240), (2560, 1440)),
    "1536P": ((2048, 1536), (0, 0), (2048, 1536)),
    "2160P": ((3840, 2880), (0, 360), (3840, 2160)),
    "3072P": ((4096, 3072), (0, 0), (4096, 3072)),
}
REAL_JSON = Path(__file__).resolve().parents[2] / "shared" / "data" / "kinect" / "recording_calibration.json"


def camera(location: str, params: list[float], radius: float, rotation: list[float], translation: list[float],
           sensor: tuple[int, int] | None) -> dict:
    entry = {"Location": location, "MetricRadius": radius, "Rt": {"Rotation": rotation, "Translation": translation},
             "Intrinsics": {"ModelType": "CALIBRATION_LensDistortionModelBrownConrady",
                            "ModelParameterCount": 14, "ModelParameters": params}}
    if sensor is not None:
        entry["SensorWidth"], entry["SensorHeight"] = sensor
    return entry


def calibration_json(depth: list[float], color: list[float], color_sensor: tuple[int, int] | None,
                     rotation: list[float] = SDK_R, translation: list[float] = SDK_T) -> bytes:
    eye = [1.0, 0, 0, 0, 1, 0, 0, 0, 1]
    return json.dumps({"CalibrationInformation": {"Cameras": [
        camera("CALIBRATION_CameraLocationD0", depth, 1.737323045730591, eye, [0, 0, 0], (1024, 1024)),
        camera("CALIBRATION_CameraLocationPV0", color, 0.65614030566253234, rotation, translation, color_sensor),
    ]}}).encode()


SDK_JSON = calibration_json(SDK_DEPTH, SDK_COLOR, (3840, 2160))


def test_sdk_transformation_references() -> None:
    """tests/Transformation/transformation.cpp of SDK 1.4 (WFOV_2X2BINNED, 2160P, mm):
    depth pixel (256, 256) at 1000 mm ↔ (-2.45376134, -1.66107690, 1000) in the depth
    camera ↔ (-37.6291695, 63.3947754, 1001.46521) in the colour camera ↔ colour pixel
    (1835.689453, 1206.290039); the SDK asserts these to 1e-3."""
    calibration = Calibration.from_k4a_json(SDK_JSON, "WFOV_2X2BINNED", "MJPG_2160P")
    depth_point, valid = calibration.depth.unproject(np.array([[256.0, 256.0]]), np.array([1.0]))
    assert valid.all()
    np.testing.assert_allclose(depth_point[0] * 1000, [-2.45376134, -1.66107690, 1000.0], atol=1e-3)
    color_point = calibration.depth_to_color(depth_point)
    np.testing.assert_allclose(color_point[0] * 1000, [-37.6291695, 63.3947754, 1001.46521], atol=1e-3)
    color_pixel, valid = calibration.color.project(np.array([[-37.6291695, 63.3947754, 1001.46521]]) / 1000)
    assert valid.all()
    np.testing.assert_allclose(color_pixel[0], [1835.689453, 1206.290039], atol=1e-3)
    back, valid = calibration.color.unproject(color_pixel, np.array([1.00146521]))
    np.testing.assert_allclose(back[0] * 1000, [-37.6291695, 63.3947754, 1001.46521], atol=1e-3)


def test_sdk_printed_intrinsics_of_a_device() -> None:
    """A device's normalised calibration and the pixel intrinsics the SDK printed for it
    (NFOV_UNBINNED, 1080P), from github.com/panispani/3DReconstruct pointCloudGen/calib.md."""
    depth = [0.5122697949409485, 0.49451231956481934, 0.4921168386936188, 0.4921667277812958, 3.1305770874023438,
             2.324939012527466, 0.1304156482219696, 3.458651542663574, 3.350114583969116, 0.6629416346549988,
             0, 0, -0.0000511557373101823, 0.00008132171933539212]
    color = [0.4967627227306366, 0.5108628273010254, 0.470907062292099, 0.6274453997612, 0.7227460145950317,
             -2.8855903148651123, 1.6327226161956787, 0.6021990180015564, -2.7196261882781982, 1.565053105354309,
             0, 0, -0.0001431911950930953, 0.0007828465895727277]
    calibration = Calibration.from_k4a_json(calibration_json(depth, color, (4096, 3072)), "NFOV_UNBINNED",
                                            "BGRA_1080P")
    d, c = calibration.depth, calibration.color
    np.testing.assert_allclose([d.cx, d.cy, d.fx, d.fy], [332.064270, 325.880615, 503.927643, 503.978729], atol=1e-3)
    np.testing.assert_allclose([c.cx, c.cy, c.fx, c.fy], [953.284424, 555.142456, 904.141541, 903.521362], atol=1e-3)
    assert (d.k[0], c.k[0], d.p1, d.p2) == pytest.approx((3.130577, 0.722746, 0.000081, -0.000051), abs=1e-6)


@pytest.mark.parametrize("depth_mode", list(SDK_DEPTH_TABLE))
def test_every_depth_mode(depth_mode: str) -> None:
    """Expected values derived by hand from the SDK's rule (scale by the binned size,
    subtract the crop and 0.5) and its table above; no published per-mode numbers exist."""
    (bw, bh), (ox, oy), size = SDK_DEPTH_TABLE[depth_mode]
    cx, cy, fx, fy = SDK_DEPTH[:4]
    got = Calibration.from_k4a_json(SDK_JSON, depth_mode, "MJPG_720P").depth
    assert (got.width, got.height) == size == DEPTH_MODES[depth_mode].size
    np.testing.assert_allclose([got.cx, got.cy, got.fx, got.fy],
                               [cx * bw - ox - 0.5, cy * bh - oy - 0.5, fx * bw, fy * bh], rtol=0, atol=1e-9)
    assert got.k == tuple(SDK_DEPTH[4:10]) and (got.p2, got.p1) == tuple(SDK_DEPTH[12:14])


@pytest.mark.parametrize("resolution", list(SDK_COLOR_TABLE))
@pytest.mark.parametrize("sensor", [(4096, 3072), (3840, 2160)])
def test_every_colour_resolution(resolution: str, sensor: tuple[int, int]) -> None:
    """Same rule for colour, for both the 4:3 calibration layout and the legacy 16:9 one
    (which the SDK first maps onto 4:3: cy' = (cy·2304 + 384)/3072, fy' = fy·2304/3072)."""
    (bw, bh), (ox, oy), size = SDK_COLOR_TABLE[resolution]
    cx, cy, fx, fy = SDK_COLOR[:4]
    if sensor == (3840, 2160):
        cy, fy = (cy * 2304 + 384) / 3072, fy * 2304 / 3072
    got = Calibration.from_k4a_json(calibration_json(SDK_DEPTH, SDK_COLOR, sensor), "NFOV_UNBINNED",
                                    f"MJPG_{resolution}").color
    assert (got.width, got.height) == size == COLOR_RESOLUTIONS[resolution].size
    np.testing.assert_allclose([got.cx, got.cy, got.fx, got.fy],
                               [cx * bw - ox - 0.5, cy * bh - oy - 0.5, fx * bw, fy * bh], rtol=0, atol=1e-9)


@pytest.mark.skipif(not REAL_JSON.exists(), reason=f"the real device calibration is absent ({REAL_JSON})")
def test_project_unproject_round_trip_with_real_distortion() -> None:
    calibration = Calibration.from_k4a_json(REAL_JSON.read_bytes(), "NFOV_UNBINNED", "MJPG_720P")
    for intrinsics in (calibration.depth, calibration.color):
        assert intrinsics.has_distortion
        u, v = np.meshgrid(np.linspace(0, intrinsics.width - 1, 17), np.linspace(0, intrinsics.height - 1, 13))
        pixels = np.stack([u.ravel(), v.ravel()], axis=-1)
        depth_m = np.linspace(0.3, 4.0, len(pixels))
        points, valid = intrinsics.unproject(pixels, depth_m)
        assert valid.mean() > 0.9
        np.testing.assert_allclose(points[valid, 2], depth_m[valid])
        back, back_valid = intrinsics.project(points[valid])
        assert back_valid.all()
        np.testing.assert_allclose(back, pixels[valid], atol=1e-4)


@pytest.mark.parametrize("depth_mode", list(DEPTH_MODES))
@pytest.mark.parametrize("resolution", ["720P", "1536P", "2160P"])
def test_to_k4a_json_round_trip(depth_mode: str, resolution: str) -> None:
    original = kinect_like_calibration(depth_mode, f"NV12_{resolution}")
    assert original.raw_json is None
    parsed = Calibration.from_k4a_json(original.to_k4a_json(), depth_mode, f"NV12_{resolution}")
    for got, want in ((parsed.depth, original.depth), (parsed.color, original.color)):
        assert (got.width, got.height) == (want.width, want.height)
        np.testing.assert_allclose([got.fx, got.fy, got.cx, got.cy], [want.fx, want.fy, want.cx, want.cy], atol=1e-9)
    np.testing.assert_allclose(parsed.depth_to_color_R, original.depth_to_color_R, atol=1e-12)
    np.testing.assert_allclose(parsed.depth_to_color_t, original.depth_to_color_t, atol=1e-12)
    assert parsed.to_k4a_json() == original.to_k4a_json()  # the parsed copy keeps the bytes


def test_device_json_is_kept_byte_for_byte() -> None:
    parsed = Calibration.from_k4a_json(SDK_JSON, "NFOV_UNBINNED", "MJPG_720P")
    assert parsed.to_k4a_json() == SDK_JSON
    assert parsed.with_modes("WFOV_UNBINNED", "MJPG_3072P").depth.width == 1024
