"""Fuzzers instead of lists: the readers of what others hand occgen (a checkpoint, a manifest, a
lock, a config, the Python API's options, a pairs list, a ``.bin``), over random mutations of real
inputs and over random values, types and bytes.  The property each time: an ``OccgenError`` of one
line, or a correct result; never another exception, never a hang, never a NaN passed on.

``OCCGEN_FUZZ_EXAMPLES`` scales every fuzzer (``make fuzz`` runs twenty times the suite's share)."""

import json
import math
import os

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from occgen.core.errors import OccgenError  # noqa: E402

from conftest import SAMPLE  # noqa: E402

#: examples per fuzzer in the suite (a few thousand in all)
EXAMPLES = int(os.environ.get("OCCGEN_FUZZ_EXAMPLES", "300"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=os.environ.get("OCCGEN_FUZZ_RANDOM") is None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])


def one_line(error: OccgenError) -> None:
    text = str(error)
    assert text and "\n" not in text and len(text) < 2000, text


#: plain values of every JSON type and then some: what a field may be replaced with
scalars = (st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats(allow_nan=True, allow_infinity=True)
           | st.text(max_size=20))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                          max_size=4), max_leaves=10)


# --------------------------------------------------------------------------- the checkpoint loader

torch = pytest.importorskip("torch")


def _tensors():
    shapes = st.lists(st.integers(0, 6), min_size=0, max_size=3)
    kinds = st.sampled_from(["zeros", "nan", "inf", "int", "double", "huge"])

    def make(shape, kind):
        t = torch.zeros(shape)
        return {"zeros": t, "nan": t + math.nan, "inf": t + math.inf, "int": t.long(), "double": t.double(),
                "huge": t + 3e38}[kind]
    return st.builds(make, shapes, kinds)


def _copy(ck):
    """A copy of checkpoint ``ck`` whose dicts are its own (its tensors are shared, never written)."""
    return {k: _copy(v) if isinstance(v, dict) else list(v) if isinstance(v, list) else v for k, v in ck.items()}


def _paths(ck, prefix=()):
    for k, v in ck.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from _paths(v, prefix + (k,))


@st.composite
def _mutations(draw, ck):
    paths = sorted(_paths(ck), key=str)
    changes = []
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(paths))
        how = draw(st.sampled_from(["value", "tensor", "drop"] if path[0] == "state_dict" else ["value", "drop"]))
        value = draw(_tensors()) if how == "tensor" else draw(values) if how == "value" else None
        changes.append((path, how, value))
    return changes


def _apply(ck, changes):
    ck = _copy(ck)
    for path, how, value in changes:
        holder = ck
        for key in path[:-1]:
            holder = holder.get(key) if isinstance(holder, dict) else None
        if not isinstance(holder, dict):
            continue
        if how == "drop":
            holder.pop(path[-1], None)
        else:
            holder[path[-1]] = value
    return ck


@pytest.fixture(scope="module")
def real_checkpoints(small_models):
    return {kind: torch.load(path, map_location="cpu", weights_only=True)
            for kind, path in zip(("apdc", "mr"), small_models)}


@pytest.mark.parametrize("kind", ["apdc", "mr"])
def test_the_checkpoint_loader_over_mutations_of_real_checkpoints(kind, real_checkpoints):
    from occgen.models import checkpoints

    real = real_checkpoints[kind]
    build = checkpoints.apdc_model if kind == "apdc" else checkpoints.mr_model

    @FUZZ
    @given(_mutations(real))
    def fuzz(changes):
        ck = _apply(real, changes)
        try:
            checked = checkpoints.checked(ck, f"{kind}.pt", kind)
            model = build(checked, f"{kind}.pt")
        except OccgenError as e:
            one_line(e)
            return
        # loaded: a network of finite weights, of the shapes its config describes
        assert all(bool(torch.isfinite(p).all()) for p in model.parameters())

    fuzz()


# ------------------------------------------------------------------ the manifest and lock readers

def test_the_manifest_reader_over_random_json(tmp_path):
    from occgen import formats

    folder = tmp_path / "folder"
    folder.mkdir()

    @FUZZ
    @given(values)
    def fuzz(data):
        (folder / formats.MANIFEST).write_text(json.dumps(data))
        try:
            manifest = formats.read_manifest(folder)
            entries = formats.shard_entries(folder)
            problems = formats.verify(folder)
        except OccgenError as e:
            one_line(e)
            return
        assert isinstance(manifest, dict) and isinstance(entries, list) and isinstance(problems, list)

    fuzz()


def test_the_lock_readers_over_random_records(tmp_path):
    from occgen.core.errors import OccgenWarning
    from occgen.storage import lock

    folder = tmp_path / "held"
    folder.mkdir()

    @FUZZ
    @given(values | st.binary(max_size=600).map(lambda b: b.decode("latin-1")))
    def fuzz(record):
        text = record if isinstance(record, str) else json.dumps(record)
        (folder / lock.LOCK).write_bytes(text.encode("utf-8", "surrogateescape")[:2048])
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OccgenWarning)
            try:
                with lock.FolderLock(folder):
                    pass
            except OccgenError as e:
                one_line(e)
        if isinstance(record, dict):
            described = lock._describe(record)
            assert isinstance(described, str) and "\n" not in described
            expiry = lock._lock_expiry(record)
            assert isinstance(expiry, float) and math.isfinite(expiry)

    fuzz()


# ------------------------------------------------------------------ configs and occgen.run

def _configs():
    from occgen.core import config
    from occgen.evaluation.evaluate import EvalConfig
    from occgen.stages.compose import ComposeConfig
    from occgen.stages.embed import EmbedConfig
    from occgen.stages.export import ExportConfig
    from occgen.stages.extract import ExtractConfig
    from occgen.stages.render import RenderConfig
    from occgen.train import ApdcConfig, MrConfig

    required = {ExtractConfig: {"annotations": "a.json", "images": "img"},
                ComposeConfig: {"faces": "faces", "objects": "objects", "num": 10},
                RenderConfig: {"scenes": "scenes"}, EmbedConfig: {"data": "pairs"},
                ApdcConfig: {"data": "pairs", "features": "features"}, MrConfig: {"data": "pairs"},
                EvalConfig: {"protocol": "lfw", "pairs": "pairs.txt", "objects": "objects"},
                ExportConfig: {"folder": "folder"}}
    return {cls: (required[cls], [f.name for f in config.settings(cls)]) for cls in required}


def test_the_config_constructors_over_random_values_and_types():
    configs = _configs()
    classes = sorted(configs, key=lambda c: c.__name__)

    @FUZZ
    @given(st.sampled_from(classes), st.data())
    def fuzz(cls, data):
        required, names = configs[cls]
        changes = data.draw(st.dictionaries(st.sampled_from(names), values | st.just(float("nan")), max_size=3))
        try:
            cfg = cls(**{**required, **changes})
        except OccgenError as e:
            one_line(e)
            return
        for name in changes:  # a value kept is one the field admits: no NaN gets through
            kept = getattr(cfg, name)
            assert not (isinstance(kept, float) and math.isnan(kept)), (name, kept)

    fuzz()


def test_occgen_run_over_random_options(tmp_path):
    import occgen
    from occgen.api import OPTIONS
    from occgen.stages.compose import ComposeConfig

    cfg = ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(tmp_path / "no-objects"), num=10)

    @FUZZ
    @given(st.dictionaries(st.sampled_from(sorted(OPTIONS) + ["bogus", "workers"]), values, max_size=3))
    def fuzz(options):
        try:
            occgen.run(cfg, str(tmp_path / "out"), **options)
        except OccgenError as e:  # refused at the edge, or by the missing objects folder after it
            one_line(e)
        else:
            raise AssertionError("composed from a folder that is not there")

    fuzz()
    assert not (tmp_path / "out").exists()


# -------------------------------------------------------------- the pairs lists and the .bin reader

@pytest.mark.parametrize("protocol", ["lfw", "cplfw", "bin"])
def test_the_pair_readers_over_random_bytes(protocol, tmp_path):
    from occgen.evaluation import protocols

    path = tmp_path / f"list.{protocol}"
    images = tmp_path / "images"
    images.mkdir(exist_ok=True)
    seeds = {"lfw": b"10\t300\nGeorge_W_Bush\t1\t2\nA\t1\tB\t2\n",
             "cplfw": b"George_W_Bush_1.jpg 1\nGeorge_W_Bush_2.jpg 1\n", "bin": b"\x80\x04\x95"}

    @FUZZ
    @given(st.binary(max_size=400) | st.builds(lambda cut, extra: seeds[protocol][:cut] + extra,
                                               st.integers(0, 60), st.binary(max_size=40)))
    def fuzz(data):
        path.write_bytes(data)
        try:
            pairs = protocols.read_pairs(protocol, str(path), None if protocol == "bin" else str(images))
        except OccgenError as e:
            one_line(e)
            return
        assert len(pairs) > 0

    fuzz()
