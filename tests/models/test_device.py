"""--device and --precision: where and in what arithmetic embed, training and eval run; float16
feature maps; train mr's cache of decoded views."""

import json

import numpy as np
import pytest

from conftest import run_cli, shard_bytes

torch = pytest.importorskip("torch")
pytest.importorskip("dlib")

from occgen import formats  # noqa: E402
from occgen.core.errors import ConfigError  # noqa: E402
from occgen.models import device  # noqa: E402
from occgen.models.recognizers import feature_info  # noqa: E402
from occgen.models.recognizers.dlib import DlibRecognizer  # noqa: E402
from occgen.stages.embed import EmbedConfig, embed  # noqa: E402
from occgen.train import ApdcConfig, MrConfig, load_pairs, train_apdc, train_mr  # noqa: E402


def _column(folder, name) -> np.ndarray:
    table = formats.read_table(folder, ["sample_id", name]).sort_by("sample_id")
    return np.stack(table.column(name).to_numpy(zero_copy_only=False)).astype(np.float32)


def test_devices_resolve_and_bad_ones_are_refused_with_the_reason(small_pairs, tmp_path):
    assert device.resolve("cpu", "fp32") == device.Placement("cpu", "fp32")
    auto = device.resolve("auto", "auto")
    assert auto.device == ("cuda:0" if torch.cuda.is_available() else "cpu")
    assert auto.precision == ("bf16" if (device.cpu_has_bf16() if auto.device == "cpu"
                                         else torch.cuda.is_bf16_supported()) else "fp32")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="PyTorch sees none"):
            device.resolve("cuda:1")
    with pytest.raises(ConfigError, match="must be one of auto, cpu, cuda"):
        EmbedConfig(data="x", device="gpu")
    with pytest.raises(ConfigError, match="one of auto, fp32, bf16"):
        MrConfig(data="x", precision="fp16")
    with pytest.raises(ConfigError, match="compile: applies to the dlib recognizer only"):
        EmbedConfig(data="x", recognizer="onnx:model.onnx", compile=True)
    bad = run_cli("train", "mr", "--pairs", small_pairs, "--out", tmp_path, "--device", "tpu", check=False)
    assert bad.returncode == 1 and "--device" in bad.stderr and "cuda[:N]" in bad.stderr
    if not torch.cuda.is_available():
        bad = run_cli("embed", "--pairs", small_pairs, "--out", tmp_path / "f", "--device", "cuda", check=False)
        assert bad.returncode != 0 and "PyTorch sees none" in bad.stderr and "Traceback" not in bad.stderr
        assert not (tmp_path / "f").exists()


def test_fp32_on_the_cpu_is_the_reference_port_and_bf16_stays_near_it(small_pairs):
    from occgen.core import imageio

    rows = formats.read_table(small_pairs, ["image"]).slice(0, 24).to_pylist()
    faces = np.stack([imageio.decode_rgb(r["image"]["bytes"]) for r in rows])
    ref_emb, ref_maps = DlibRecognizer()(faces, ("level3",))
    emb, maps = DlibRecognizer(placement=device.resolve("cpu", "fp32"))(faces, ("level3",))
    assert np.array_equal(emb, ref_emb) and np.array_equal(maps["level3"], ref_maps["level3"])
    low_emb, low_maps = DlibRecognizer(placement=device.resolve("cpu", "bf16"))(faces, ("level3",))
    assert low_emb.dtype == np.float32 and low_maps["level3"].shape == ref_maps["level3"].shape
    # dlib's same-person threshold is 0.6: bf16 moves a descriptor by about 1% of that
    assert np.linalg.norm(low_emb - ref_emb, axis=1).max() < 0.03
    rel = np.linalg.norm(low_maps["level3"] - ref_maps["level3"]) / np.linalg.norm(ref_maps["level3"])
    assert 0 < rel < 0.03


def test_embed_precision_and_map_dtype_are_recorded_and_resume_checks_them(small_pairs, small_features, tmp_path):
    config = formats.read_manifest(small_features)["config"]
    assert config["device"] == "cpu" and config["precision"] == device.resolve("cpu").precision
    assert config["map_dtype"] == "float16"
    maps = formats.read_table(small_features, ["feature_map"]).schema.field("feature_map").type
    assert str(maps.value_type) == "halffloat"
    exact = tmp_path / "f32"
    embed(EmbedConfig(data=str(small_pairs), precision="fp32", map_dtype="float32"), str(exact))
    assert formats.read_manifest(exact)["config"]["precision"] == "fp32"
    assert str(formats.read_table(exact, ["feature_map"]).schema.field("feature_map").type.value_type) == "float"
    assert formats.verify(exact) == [] and formats.verify(small_features) == []
    rel = np.linalg.norm(_column(small_features, "feature_map") - _column(exact, "feature_map")) / \
        np.linalg.norm(_column(exact, "feature_map"))
    assert rel < 0.03
    before = shard_bytes(exact)
    bad = run_cli("embed", "--pairs", small_pairs, "--out", exact, "--precision", "bf16", check=False)
    assert bad.returncode != 0 and "precision" in bad.stderr and "--overwrite" in bad.stderr
    assert shard_bytes(exact) == before
    # a folder from before schema version 2 (float32 maps, no precision recorded) verifies and reads
    path = exact / formats.MANIFEST
    manifest = json.loads(path.read_text())
    manifest["schema_version"] = 1
    del manifest["config"]["precision"]
    path.write_text(json.dumps(manifest))
    assert formats.verify(exact) == []
    assert feature_info(str(exact))["precision"] == "fp32"


def test_apdc_trains_on_float16_and_float32_maps_alike(small_pairs, small_features, tmp_path):
    exact = tmp_path / "f32"
    embed(EmbedConfig(data=str(small_pairs), precision="fp32", map_dtype="float32"), str(exact))
    half = train_apdc(ApdcConfig(data=str(small_pairs), features=str(small_features), epochs=8, precision="fp32"),
                      str(tmp_path / "a16.pt"))
    full = train_apdc(ApdcConfig(data=str(small_pairs), features=str(exact), epochs=8, precision="fp32"),
                      str(tmp_path / "a32.pt"))
    assert half["features_precision"] == device.resolve("cpu").precision and full["features_precision"] == "fp32"
    # 80 validation scenes: a few may change side
    assert abs(half["val_accuracy"] - full["val_accuracy"]) <= 0.1
    assert half["val_accuracy"] > half["constant_accuracy"] + 0.3


def test_mr_cache_is_made_once_reused_and_gives_the_same_training(small_pairs, tmp_path):
    plain = load_pairs(str(small_pairs), 64)
    cached = load_pairs(str(small_pairs), 64, str(tmp_path / "cache"))
    assert isinstance(cached["x_next"], np.memmap)
    for key in ("scenes", "x_next", "scene_of", "ratio", "trial", "needed", "identities"):
        assert np.array_equal(np.asarray(plain[key]), np.asarray(cached[key])), key
    # each scene's x_t is decoded once, and the rows of a scene point at it
    assert len(plain["scenes"]) == len(set(plain["scene_of"])) < len(plain["x_next"])
    (folder,) = (tmp_path / "cache").iterdir()
    stamp = (folder / "x_next.npy").stat().st_mtime_ns
    cfg = MrConfig(data=str(small_pairs), epochs=2, precision="fp32", cache=str(tmp_path / "cache"))
    a = train_mr(cfg, str(tmp_path / "a" / "mr.pt"))
    assert (folder / "x_next.npy").stat().st_mtime_ns == stamp
    b = train_mr(cfg.replace(cache=None), str(tmp_path / "b" / "mr.pt"))  # its own cache, in b/.cache
    assert (tmp_path / "b" / ".cache").is_dir()
    c = train_mr(cfg.replace(loader_workers=2), str(tmp_path / "c" / "mr.pt"))
    wa, wb, wc = (torch.load(tmp_path / n / "mr.pt", weights_only=True)["state_dict"] for n in "abc")
    assert all(torch.equal(wa[k], wb[k]) and torch.equal(wa[k], wc[k]) for k in wa)
    assert a["val_mae"] == b["val_mae"] == c["val_mae"] and a["precision"] == "fp32"


def test_mr_in_bf16_learns_as_fp32_does(small_pairs, tmp_path):
    fp32 = train_mr(MrConfig(data=str(small_pairs), epochs=6, precision="fp32"), str(tmp_path / "a" / "mr.pt"))
    bf16 = train_mr(MrConfig(data=str(small_pairs), epochs=6, precision="bf16"), str(tmp_path / "b" / "mr.pt"))
    assert bf16["precision"] == "bf16" and bf16["loss_per_epoch"] != fp32["loss_per_epoch"]
    assert bf16["val_mae"] < 0.75 * bf16["constant"]["val_mae"]
    assert abs(bf16["val_mae"] - fp32["val_mae"]) < 0.25 * fp32["val_mae"]


def test_apdc_maps_are_cached_memory_mapped_once_and_read_back_exactly(small_pairs, small_features, tmp_path):
    from occgen.train import load_features

    plain = load_features(str(small_features), str(small_pairs))
    cached = load_features(str(small_features), str(small_pairs), str(tmp_path / "cache"))
    assert isinstance(cached["maps"], np.memmap) and cached["maps"].dtype == np.float16
    for key in ("maps", "mirror_maps", "embeddings", "labels", "identities", "sample_ids"):
        assert np.array_equal(np.asarray(plain[key]), np.asarray(cached[key])), key
    table = formats.read_table(small_features, ["feature_map"])
    assert np.array_equal(np.asarray(cached["maps"][3]), table.column("feature_map")[3].values.to_numpy())
    (folder,) = (tmp_path / "cache").iterdir()
    stamp = (folder / "feature_map.npy").stat().st_mtime_ns
    cfg = ApdcConfig(data=str(small_pairs), features=str(small_features), epochs=3, cache=str(tmp_path / "cache"))
    a = train_apdc(cfg, str(tmp_path / "a" / "apdc.pt"))
    b = train_apdc(cfg, str(tmp_path / "b" / "apdc.pt"))
    assert (folder / "feature_map.npy").stat().st_mtime_ns == stamp
    assert a["loss_per_epoch"] == b["loss_per_epoch"] and a["confusion"] == b["confusion"]
