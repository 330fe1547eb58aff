"""Checkpoint round trip, format checks, and import of the authors' PointNetPGAP checkpoints."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from pnpgap.training.checkpoint import (  # noqa: E402
    FORMAT_VERSION,
    build_place_model,
    file_sha256,
    load_checkpoint,
    save_checkpoint,
)
from torch import nn  # noqa: E402

from pnpgap_infer.contract import PreprocessConfig  # noqa: E402
from pnpgap_infer.errors import ModelFileError  # noqa: E402


def _small_model(slc: bool = True) -> object:
    torch.manual_seed(0)
    return build_place_model("pgap", {"local_dim": 8, "descriptor_dim": 32}, 5, slc=slc)


def test_round_trip_keeps_weights_and_facts(tmp_path: Path) -> None:
    model = _small_model()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    points = torch.randn(3, 50, 3)
    model.train()
    loss = model(points)[0].sum() + model(points)[1].sum()
    loss.backward()
    optimizer.step()
    model.eval()
    with torch.no_grad():
        expected = model(points)
    preprocess = PreprocessConfig(num_points=256, max_range_m=50.0)
    path = save_checkpoint(
        tmp_path / "ckpt" / "best.pt",
        model=model,
        model_kind="pgap",
        preprocess=preprocess,
        train_config={"train": {"lr": 1e-3, "sizes": (1, 2)}, "out": tmp_path},
        epoch=7,
        metrics={"val_recall_at_1": 0.5},
        optimizer_state=optimizer.state_dict(),
    )
    raw = torch.load(path, weights_only=True)
    assert raw["format_version"] == FORMAT_VERSION
    assert set(raw) >= {"model_hparams", "preprocess", "num_segments", "slc", "state_dict"}
    loaded = load_checkpoint(path)
    assert loaded.source == "pnpgap"
    assert loaded.epoch == 7 and loaded.num_segments == 5 and loaded.slc
    assert loaded.preprocess == preprocess
    assert loaded.metrics == {"val_recall_at_1": 0.5}
    assert loaded.train_config["train"]["sizes"] == [1, 2]
    assert loaded.sha256 == file_sha256(path)
    assert not loaded.model.training
    with torch.no_grad():
        got = loaded.model(points)
    torch.testing.assert_close(got[0], expected[0], rtol=0, atol=0)
    torch.testing.assert_close(got[1], expected[1], rtol=0, atol=0)
    # The optimiser state restores into a fresh optimiser (resume).
    fresh = torch.optim.AdamW(loaded.model.parameters(), lr=1e-3)
    fresh.load_state_dict(loaded.optimizer_state)
    # No temp files left behind by the atomic write.
    assert [p.name for p in path.parent.iterdir()] == ["best.pt"]


def test_no_slc_round_trip(tmp_path: Path) -> None:
    model = _small_model(slc=False)
    path = save_checkpoint(
        tmp_path / "a.pt",
        model=model,
        model_kind="pgap",
        preprocess=PreprocessConfig(),
        train_config={},
        epoch=0,
        metrics={},
    )
    loaded = load_checkpoint(path)
    assert loaded.model.slc_head is None and not loaded.slc and loaded.num_segments == 0


def test_unknown_format_version_is_clear(tmp_path: Path) -> None:
    path = save_checkpoint(
        tmp_path / "a.pt",
        model=_small_model(),
        model_kind="pgap",
        preprocess=PreprocessConfig(),
        train_config={},
        epoch=0,
        metrics={},
    )
    raw = torch.load(path, weights_only=True)
    raw["format_version"] = 99
    torch.save(raw, path)
    with pytest.raises(ModelFileError, match="format_version 99") as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("content", [b"", b"not a checkpoint at all", None])
def test_truncated_or_foreign_files(tmp_path: Path, content: bytes | None) -> None:
    path = tmp_path / "bad.pt"
    if content is None:  # a real checkpoint cut in half
        save_checkpoint(
            path,
            model=_small_model(),
            model_kind="pgap",
            preprocess=PreprocessConfig(),
            train_config={},
            epoch=0,
            metrics={},
        )
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    else:
        path.write_bytes(content)
    with pytest.raises(ModelFileError) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


def test_foreign_dict_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "dict.pt"
    torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(ModelFileError, match="not a pnpgap checkpoint"):
        load_checkpoint(path)
    with pytest.raises(ModelFileError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_mismatched_weights_are_a_model_file_error(tmp_path: Path) -> None:
    path = save_checkpoint(
        tmp_path / "a.pt",
        model=_small_model(),
        model_kind="pgap",
        preprocess=PreprocessConfig(),
        train_config={},
        epoch=0,
        metrics={},
    )
    raw = torch.load(path, weights_only=True)
    raw["model_hparams"]["descriptor_dim"] = 64
    torch.save(raw, path)
    with pytest.raises(ModelFileError, match="do not fit"):
        load_checkpoint(path)


# --- the authors' layout -------------------------------------------------------------------


def _conv_bn_relu(c_in: int, c_out: int) -> list[nn.Module]:
    return [nn.Conv1d(c_in, c_out, 1), nn.BatchNorm1d(c_out, momentum=0.1), nn.ReLU()]


class _AuthorsBackbone(nn.Module):
    """Their PointNet feature extractor without T-Net: h1 (3-64-64), h2 (64-64-128-c)."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.h1 = nn.Sequential(*_conv_bn_relu(3, 64), *_conv_bn_relu(64, 64))
        self.h2 = nn.Sequential(
            *_conv_bn_relu(64, 64), *_conv_bn_relu(64, 128), *_conv_bn_relu(128, c)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, 3) -> (B, c, N)
        return self.h2(self.h1(x.transpose(1, 2)))


class _AuthorsPGAP(nn.Module):
    """Their forward: [mean over actual N, Gram / (num_points - 1)] -> fc_out -> L2 norm."""

    def __init__(self, c: int, num_points: int) -> None:
        super().__init__()
        self.GLOBAL_module = _AuthorsBackbone(c)
        self.fc_out = nn.Linear(c + c * c, 256)
        self.num_points = num_points

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.GLOBAL_module(x)  # (B, c, N)
        mean = f.mean(dim=-1)
        gram = torch.bmm(f, f.transpose(1, 2)) / (self.num_points - 1)
        out = self.fc_out(torch.cat([mean, gram.flatten(1)], dim=1))
        return nn.functional.normalize(out, p=2, dim=-1)


class _AuthorsSegmentLoss(nn.Module):
    def __init__(self, n_classes: int) -> None:
        super().__init__()
        self.classifier = nn.Sequential(
            nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 64), nn.ReLU(), nn.Linear(64, n_classes)
        )


class _AuthorsWrapper(nn.Module):
    def __init__(self, num_points: int, slc: bool) -> None:
        super().__init__()
        self.model = _AuthorsPGAP(16, num_points)
        if slc:
            self.sec_loss = _AuthorsSegmentLoss(7)


def _authors_checkpoint(path: Path, num_points: int, slc: bool) -> _AuthorsWrapper:
    torch.manual_seed(3)
    wrapper = _AuthorsWrapper(num_points, slc)
    # A few train-mode forwards so the BN running statistics are not the identity.
    wrapper.train()
    with torch.no_grad():
        for _ in range(3):
            wrapper.model(torch.randn(4, 300, 3) * 5)
    wrapper.eval()
    arch = "PointNetPGAP-LazyTripletLoss_L2" + ("-segment_loss-m0.5" if slc else "")
    torch.save(
        {
            "arch": arch,
            "epoch": 41,
            "state_dict": wrapper.state_dict(),
            "monitor_best": {"epoch": 41, "recall": 0.61},
            "config": {"max_points": num_points, "trainer": {"epochs": 70}},
        },
        path,
    )
    return wrapper


@pytest.mark.parametrize("slc", [True, False])
def test_authors_checkpoint_imports_with_same_descriptors(tmp_path: Path, slc: bool) -> None:
    num_points = 512
    path = tmp_path / "best_model.pth"
    wrapper = _authors_checkpoint(path, num_points, slc)
    assert len(wrapper.state_dict()) == (43 if slc else 37)
    loaded = load_checkpoint(path)
    assert loaded.source == "authors"
    assert loaded.slc is slc and loaded.num_segments == (7 if slc else 0)
    assert loaded.model_hparams["gram_divisor"] == num_points - 1
    assert loaded.preprocess.num_points == num_points
    assert loaded.epoch == 41
    assert loaded.metrics["authors_monitor_recall"] == pytest.approx(0.61)
    torch.manual_seed(5)
    # Their fixed divisor must hold for point counts other than the configured one too.
    for n in (num_points, 300):
        points = torch.randn(3, n, 3) * 10
        with torch.no_grad():
            theirs = wrapper.model(points)
            ours, log_probs = loaded.model(points)
        torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-5)
        if slc:
            expected = nn.functional.log_softmax(wrapper.sec_loss.classifier(theirs), dim=-1)
            torch.testing.assert_close(log_probs, expected, rtol=0, atol=1e-5)
        else:
            assert log_probs is None


def test_authors_checkpoint_with_unknown_keys_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "ckpt.pth"
    _authors_checkpoint(path, 512, slc=False)
    raw = torch.load(path, weights_only=True)
    raw["state_dict"]["model.GLOBAL_module.tnet.weight"] = torch.zeros(3)
    torch.save(raw, path)
    with pytest.raises(ModelFileError, match="does not know") as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)
