"""CLI: a map built with KITTI poses answers with the places' full poses; ``info`` on a pcap."""

from __future__ import annotations

import importlib.util
import json
import math
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pnpgap_infer.cli import app

pytest.importorskip("onnx")
runner = CliRunner()
OUSTER = Path(__file__).resolve().parents[3] / "shared" / "data" / "ouster"
PCAP = OUSTER / "OS-0-128-U1_v2.3.0_1024x10.pcap"
HAS_SDK = importlib.util.find_spec("ouster") is not None


def invoke(*args: str) -> tuple[int, str]:
    result = runner.invoke(app, list(args), terminal_width=200)
    return result.exit_code, result.output


def yawed(yaw_deg: float, x: float) -> np.ndarray:
    yaw = math.radians(yaw_deg)
    matrix = np.eye(4)
    matrix[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    matrix[:3, 3] = (x, 2.0 * x, 0.5)
    return matrix


def test_query_json_gives_the_stored_full_pose_of_a_kitti_built_map(
    tmp_path: Path, make_tiny_onnx: Callable[..., Path]
) -> None:
    model = make_tiny_onnx(path=tmp_path / "model" / "model.onnx")
    folder = tmp_path / "scans"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        cloud = rng.standard_normal((600, 4)) * rng.uniform(0.5, 5.0, 4) + rng.uniform(-5, 5, 4)
        cloud.astype("<f4").tofile(folder / f"{i:06d}.bin")
    poses = [yawed(30.0 * i, float(i)) for i in range(4)]
    text = "".join(" ".join(f"{v:.12f}" for v in p[:3].reshape(-1)) + "\n" for p in poses)
    (tmp_path / "poses.kitti").write_text(text)
    db = tmp_path / "map" / "index.faiss"
    code, out = invoke(
        "index", "build", str(folder), "--db", str(db), "--model", str(model),
        "--poses", str(tmp_path / "poses.kitti"), "--json",
    )  # fmt: skip
    assert code == 0, out
    code, out = invoke("query", str(folder / "000002.bin"), "--db", str(db), "-k", "1", "--json")
    assert code == 0, out
    (match,) = json.loads(out)
    assert match["scan_id"].endswith("000002.bin")
    np.testing.assert_allclose(match["place_pose"], poses[2], atol=1e-9)
    np.testing.assert_allclose(match["pose"], poses[2][:3, 3], atol=1e-9)
    code, out = invoke("info", str(db), "--json")
    facts = json.loads(out)
    assert (facts["places_with_position"], facts["places_with_orientation"]) == (4, 4)
    assert facts["format_version"] == 3
    # With stored points the match is registered: --pose then gives the composed closure.
    pytest.importorskip("small_gicp")
    kept = tmp_path / "kept" / "index.faiss"
    code, out = invoke(
        "index", "build", str(folder), "--db", str(kept), "--model", str(model),
        "--poses", str(tmp_path / "poses.kitti"), "--keep-points", "2000",
    )  # fmt: skip
    assert code == 0, out
    drifted = poses[2].copy()
    drifted[:3, 3] += (0.0, 0.5, 0.0)
    pose_text = " ".join(f"{v:.12f}" for v in drifted[:3].reshape(-1))
    scan = str(folder / "000002.bin")
    code, out = invoke("query", scan, "--db", str(kept), "-k", "1", "--pose", pose_text, "--json")
    assert code == 0, out
    (match,) = json.loads(out)
    closure = match["loop_closure"]
    assert closure is not None and match["relative_pose"] is not None
    np.testing.assert_allclose(closure["implied_query_pose"], poses[2], atol=1e-3)
    assert closure["translation_error_m"] == pytest.approx(0.5, abs=1e-3)
    code, out = invoke("query", scan, "--db", str(kept), "--pose", "1 2 3", "--json")
    assert code == 2 and "expected 7 numbers" in out
    code, out = invoke("query", scan, "--db", str(kept), "--pose", "0 0 0 0 0 0 0", "--json")
    assert code == 2 and "zero norm" in out


def write_pcap(path: Path, payloads: list[bytes]) -> Path:
    """A little-endian libpcap file (Ethernet link type) holding ``payloads`` as records."""
    data = struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 1)
    for stamp, payload in enumerate(payloads):
        data += struct.pack("<IIII", stamp, 0, len(payload), len(payload)) + payload
    path.write_bytes(data)
    return path


METADATA = {
    "prod_line": "OS-1-64",
    "prod_sn": "992000000001",
    "build_rev": "v2.4.0",
    "lidar_mode": "2048x10",
    "data_format": {"columns_per_frame": 2048, "pixels_per_column": 64},
}


def test_info_describes_an_ouster_pcap_from_its_metadata(tmp_path: Path) -> None:
    pcap = write_pcap(tmp_path / "drive.pcap", [bytes(100), bytes(60), bytes(8)])
    (tmp_path / "drive.json").write_text(json.dumps(METADATA))
    code, out = invoke("info", str(pcap), "--json")
    assert code == 0, out
    facts = json.loads(out)
    assert facts["kind"] == "pcap" and facts["packets"] == 3
    sensor = facts["sensor"]
    assert (sensor["product"], sensor["columns_x_rows"], sensor["firmware"]) == (
        "OS-1-64",
        "2048 x 64",
        "v2.4.0",
    )
    if not HAS_SDK:
        # The one line that says how to get frames: the [ouster] extra, shown as text.
        assert facts["frames"] is None
        assert "needs ouster-sdk" in facts["frames_note"]
        assert "'.[ouster]'" in facts["frames_note"]
        code, out = invoke("info", str(pcap))
        assert code == 0 and "'.[ouster]'" in out and "2048 x 64" in out
    else:
        # ouster-sdk refuses this metadata (no beam intrinsics): info still shows what it says.
        assert facts["frames"] is None
        assert "ouster-sdk cannot read the frames" in facts["frames_note"]


def test_info_on_a_pcap_without_metadata_or_not_a_pcap_is_one_line(tmp_path: Path) -> None:
    pcap = write_pcap(tmp_path / "drive.pcap", [bytes(10)])
    code, out = invoke("info", str(pcap))
    assert code == 1 and out.count("error (") == 1
    assert "drive.json" in out and "--metadata" in out
    other = tmp_path / "other.json"
    other.write_text(json.dumps(METADATA))
    code, out = invoke("info", str(pcap), "--metadata", str(other), "--json")
    assert code == 0 and json.loads(out)["metadata"] == str(other)
    fake = tmp_path / "fake.pcap"
    fake.write_bytes(b"GIF89a" + bytes(40))
    (tmp_path / "fake.json").write_text(json.dumps(METADATA))
    code, out = invoke("info", str(fake))
    assert code == 1 and "not a libpcap file" in out and "fake.pcap" in out
    truncated = write_pcap(tmp_path / "cut.pcap", [bytes(100)])
    truncated.write_bytes(truncated.read_bytes()[:-10])
    (tmp_path / "cut.json").write_text(json.dumps(METADATA))
    code, out = invoke("info", str(truncated))
    assert code == 1 and "past the end" in out
    (tmp_path / "drive.json").write_text(json.dumps({"prod_line": "OS-1-64"}))
    code, out = invoke("info", str(pcap))
    assert code == 1 and "no data_format" in out


def test_info_on_the_real_os0_recording(tmp_path: Path) -> None:
    if not PCAP.is_file() or not PCAP.with_suffix(".json").is_file():
        pytest.skip(
            f"{PCAP} (and its .json) not present (only in the developers' and CI checkouts)"
        )
    code, out = invoke("info", str(PCAP), "--json")
    assert code == 0, out
    facts = json.loads(out)
    assert facts["sensor"]["product"] == "OS-0-128"
    assert facts["sensor"]["columns_x_rows"] == "1024 x 128"
    assert facts["frames"] == (1 if HAS_SDK else None)
