"""Property-based bad checkpoints: config.json edits and broken bytes, model.safetensors bytes, weights of
the wrong shape, dtype or value, pickles disguised as model.safetensors, and the viewer's loader
(app/models.py) on the real tiny LLM. Also: the project's sources hold no pickle, torch.load, eval or exec.

Every case must give a ``CheckpointError`` (``ModelLoadError`` in the viewer) naming the file and what is
wrong, leave the modules untouched and the files unchanged, or load exactly the weights on disk.

Generated cases (``max_examples``, derandomized): 150 + 100 + 80 + 30 = 360 in all.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import pickle
import re
import shutil
import struct
import tokenize
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import currently_in_test_context, event, given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save
from test_fuzz_data import tree_digest
from torch import nn

from app.models import BASELINE, load_models
from model.assemble import ModelLoadError, build_bevlm
from model.lm.checkpoint import (
    CONFIG_FILE,
    FORMAT,
    WEIGHTS_FILE,
    CheckpointError,
    LlmRef,
    load_checkpoint,
    save_checkpoint,
    save_module_subset,
)
from model.lm.llm import LoadedLlm, TinySpec, load_llm
from model.train.config import tiny_preset

REPO = Path(__file__).resolve().parents[1]
MODULE_NAMES = ("encoder", "head")


def fuzz_settings(max_examples: int) -> settings:
    """Reproducible in CI (derandomized, no example database written into the repository)."""
    return settings(max_examples=max_examples, deadline=None, derandomize=True, database=None)


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


_SPECIAL_NUMBERS = (10**400, 2**63, 1e300, 0, 1, -1, 0.5)
TEXT = st.text(max_size=6) | st.text(st.characters(categories=["Cs", "Zl", "Cc"]), min_size=1, max_size=2)
JSON_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**70), 2**70),
    st.sampled_from(_SPECIAL_NUMBERS),
    TEXT,
)
JSON_VALUES = st.recursive(
    JSON_SCALARS,
    lambda children: st.lists(children, max_size=3) | st.dictionaries(TEXT, children, max_size=3),
    max_leaves=6,
)


def json_nodes(value: Any, path: tuple = ()) -> list[tuple]:
    """The path (keys and list indices) of every node below the top level."""
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    out = []
    for key, child in items:
        out.append((*path, key))
        out.extend(json_nodes(child, (*path, key)))
    return out


@st.composite
def json_edits(draw: st.DrawFn, document: Any, values: st.SearchStrategy) -> Any:
    """``document`` with one node replaced (by one of ``values``), removed or renamed."""
    document = copy.deepcopy(document)
    path = draw(st.sampled_from(json_nodes(document)))
    parent = document
    for key in path[:-1]:
        parent = parent[key]
    kinds = ["replace", "replace", "remove", "rename"] if isinstance(parent, dict) else ["replace", "remove"]
    kind = draw(st.sampled_from(kinds))
    if kind == "replace":
        parent[path[-1]] = draw(values)
    elif kind == "remove":
        del parent[path[-1]]
    else:
        parent[draw(TEXT)] = parent.pop(path[-1])
    return document


def corrupt_bytes(data: bytes, draw: st.DrawFn) -> bytes:
    """Truncated, not UTF-8, an integer over Python's 4300-digit limit, nested too deeply, or random."""
    kind = draw(st.sampled_from(["truncate", "not_utf8", "huge_int", "deep", "random"]))
    at = draw(st.integers(0, len(data)))
    if kind == "truncate":
        return data[: min(at, len(data) - 1)]
    if kind == "not_utf8":
        return data[:at] + draw(st.sampled_from([b"\xff", b"\xc3", b"\xed\xa0\x80"])) + data[at:]
    if kind == "huge_int":
        return b'{"version": ' + b"1" * 5000 + b"}"
    if kind == "deep":
        return b"[" * 100_000
    return draw(st.binary(max_size=64))


# ---------------------------------------------------------------------------------------------
# A small checkpoint of plain modules (the format does not care what the modules are)


def small_modules(seed: int) -> dict[str, nn.Module]:
    """Float weights and BatchNorm's int64 ``num_batches_tracked``, so dtypes of both kinds are stored."""
    torch.manual_seed(seed)
    modules = {"encoder": nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4)), "head": nn.Linear(4, 2)}
    modules["encoder"][1].running_mean.uniform_()  # not the all-zero default, so a load is visible
    return modules


@dataclass(frozen=True)
class Ckpt:
    pristine: Path  # the checkpoint directory as saved; never edited
    work: Path  # the copy the cases edit
    meta: dict  # pristine config.json
    tensors: dict[str, torch.Tensor]  # pristine weights

    @property
    def config_path(self) -> Path:
        return self.work / CONFIG_FILE

    @property
    def weights_path(self) -> Path:
        return self.work / WEIGHTS_FILE

    def restore(self) -> None:
        shutil.rmtree(self.work)
        shutil.copytree(self.pristine, self.work)

    def write_weights(self, data: bytes, fix_sha: bool) -> None:
        """New weight bytes; with ``fix_sha`` config.json names their sha256, so the parser is reached."""
        self.weights_path.write_bytes(data)
        if fix_sha:
            meta = {**self.meta, "weights_sha256": sha256(data)}
            self.config_path.write_text(json.dumps(meta))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Ckpt:
    root = tmp_path_factory.mktemp("checkpoint")
    pristine = save_checkpoint(
        root / "pristine", small_modules(0), config={"lr": 0.1}, llm=LlmRef("tiny", "ab" * 32)
    )
    work = root / "work"
    shutil.copytree(pristine, work)
    meta = json.loads((pristine / CONFIG_FILE).read_text())
    return Ckpt(pristine, work, meta, load_file(pristine / WEIGHTS_FILE))


def try_load(ckpt: Ckpt) -> CheckpointError | None:
    """Load into fresh modules. An error must name the checkpoint and leave the modules as they were; a
    load must give exactly the tensors in the file, all finite. Nothing on disk may change."""
    modules = small_modules(1)
    before = {f"{n}.{k}": v.clone() for n, m in modules.items() for k, v in m.state_dict().items()}
    on_disk = tree_digest(ckpt.work)
    try:
        load_checkpoint(ckpt.work, modules)
    except CheckpointError as e:
        assert str(ckpt.work) in str(e), e
        after = {f"{n}.{k}": v for n, m in modules.items() for k, v in m.state_dict().items()}
        assert all(torch.equal(before[k], after[k]) for k in before), "a failed load changed a module"
        error = e
    else:
        stored = load_file(ckpt.weights_path)
        loaded = {f"{n}.{k}": v for n, m in modules.items() for k, v in m.state_dict().items()}
        assert loaded.keys() == stored.keys()
        assert all(torch.equal(loaded[k], stored[k]) and loaded[k].dtype == stored[k].dtype for k in stored)
        assert all(torch.isfinite(v).all() for v in loaded.values() if v.is_floating_point())
        error = None
    assert tree_digest(ckpt.work) == on_disk
    if currently_in_test_context():  # the mix, in pytest --hypothesis-show-statistics
        event("refused" if error else "loaded")
    return error


def test_pristine_checkpoint_loads(ckpt: Ckpt) -> None:
    assert try_load(ckpt) is None


def test_a_module_subset_loads_as_its_own_checkpoint(ckpt: Ckpt, tmp_path: Path) -> None:
    # The init of a stage that trains the other modules anew: the kept module's exact tensors, the same
    # LLM reference and config, and a strict load that wants just that module.
    subset = save_module_subset(ckpt.pristine, tmp_path / "encoder_only", ["encoder"])
    encoder = small_modules(1)["encoder"]
    info = load_checkpoint(subset, {"encoder": encoder})
    assert info.modules == ("encoder",) and info.config == {"lr": 0.1}
    assert info.llm == LlmRef("tiny", "ab" * 32)
    stored = {k.removeprefix("encoder."): v for k, v in ckpt.tensors.items() if k.startswith("encoder.")}
    assert all(torch.equal(encoder.state_dict()[k], v) for k, v in stored.items())
    with pytest.raises(CheckpointError, match="not \\['planner'\\]"):
        save_module_subset(ckpt.pristine, tmp_path / "planner", ["planner"])
    assert not (tmp_path / "planner").exists()


def test_a_module_subset_of_a_torn_checkpoint_is_refused(ckpt: Ckpt, tmp_path: Path) -> None:
    torn = tmp_path / "torn"
    shutil.copytree(ckpt.pristine, torn)
    data = bytearray((torn / WEIGHTS_FILE).read_bytes())
    data[-1] ^= 0xFF
    (torn / WEIGHTS_FILE).write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="do not match the sha256"):
        save_module_subset(torn, tmp_path / "out", ["encoder"])


def expected_config_problem(meta: Any, ckpt: Ckpt) -> str | None:
    """What is wrong with a config.json document, as the message must say it (None: it loads)."""
    config = str(ckpt.config_path)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        return f"{config}: not a {FORMAT} config"
    if type(meta.get("version")) is not int or meta["version"] != 1:
        return f"{config}: version"
    modules, llm = meta.get("modules"), meta.get("llm")
    if not isinstance(modules, list) or not isinstance(meta.get("weights_sha256"), str):
        return f"{config}: 'modules' or 'weights_sha256' is missing"
    if not all(isinstance(m, str) and m and "." not in m for m in modules) or len(set(modules)) != len(
        modules
    ):
        return f"{config}: 'modules' must be distinct names"
    if llm is not None and not (
        isinstance(llm, dict)
        and isinstance(llm.get("name"), str)
        and isinstance(llm.get("content_hash"), str)
    ):
        return f"{config}: 'llm' must be null or"
    if meta["weights_sha256"] != ckpt.meta["weights_sha256"]:
        return f"{ckpt.weights_path}: contents do not match the sha256 in {CONFIG_FILE}"
    if set(modules) != set(MODULE_NAMES):
        return f"{ckpt.work}: holds modules"
    return None


@fuzz_settings(150)
@given(data=st.data())
def test_config_edits_and_broken_config_files(ckpt: Ckpt, data: st.DataObject) -> None:
    odd = st.sampled_from([FORMAT, 1, True, 1.0, list(MODULE_NAMES), ["head", "encoder", "head"], ["a.b"]])
    if data.draw(st.booleans(), label="edit the document (else its bytes)"):
        text = json.dumps(data.draw(json_edits(ckpt.meta, JSON_VALUES | odd)))
        expect = expected_config_problem(json.loads(text), ckpt)
    else:
        text = None
        content = corrupt_bytes(json.dumps(ckpt.meta).encode(), data.draw)
    try:
        if text is not None:
            ckpt.config_path.write_text(text)
        else:
            ckpt.config_path.write_bytes(content)
        error = try_load(ckpt)
    finally:
        ckpt.restore()
    if text is None:  # broken bytes: unreadable, or (random bytes) a document that is not a config
        assert error is not None and str(error).startswith(f"{ckpt.config_path}: "), error
    elif expect is None:
        assert error is None, error
    else:
        assert error is not None and expect in str(error), f"expected {expect!r}, got {error!r}"


def safetensors_edits(draw: st.DrawFn, original: bytes) -> bytes:
    """Truncated, bytes flipped, the header rewritten (dtype, shape, offsets), or random bytes."""
    kind = draw(st.sampled_from(["truncate", "flip", "header", "header", "random"]))
    if kind == "truncate":
        return original[: draw(st.integers(0, len(original) - 1))]
    if kind == "flip":
        data = bytearray(original)
        for _ in range(draw(st.integers(1, 4))):
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        return bytes(data)
    if kind == "random":
        return draw(st.binary(max_size=64))
    (n,) = struct.unpack("<Q", original[:8])
    header = json.loads(original[8 : 8 + n])
    key = draw(st.sampled_from(sorted(k for k in header if k != "__metadata__")))
    field = draw(st.sampled_from(["dtype", "shape", "data_offsets"]))
    header[key][field] = draw(
        st.sampled_from(["F16", "F64", "BF16", "I64", "U8", "BOOL", "C64", "F8_E4M3", "F8_E8M0", "I4", "XX"])
        | st.lists(st.integers(-1, 40) | st.sampled_from([2**40, 2**64]), max_size=3)
        | JSON_SCALARS
    )
    encoded = json.dumps(header).encode()
    return struct.pack("<Q", len(encoded)) + encoded + original[8 + n :]


@fuzz_settings(100)
@given(data=st.data())
def test_broken_safetensors_bytes(ckpt: Ckpt, data: st.DataObject) -> None:
    original = (ckpt.pristine / WEIGHTS_FILE).read_bytes()
    content = data.draw(st.composite(lambda draw: safetensors_edits(draw, original))())
    fix_sha = data.draw(st.integers(0, 3), label="config names the new sha256 (else the old)") > 0
    try:
        ckpt.write_weights(content, fix_sha)
        error = try_load(ckpt)
    finally:
        ckpt.restore()
    if content == original:
        assert error is None
    elif not fix_sha:
        assert error is not None and f"{ckpt.weights_path}: contents do not match the sha256" in str(error)
    elif error is not None:
        message = str(error)
        assert message.startswith(
            (f"{ckpt.weights_path}: not a valid safetensors file", f"{ckpt.work}: checkpoint does not fit")
        ), message


_DTYPES = (
    torch.float16,
    torch.float64,
    torch.bfloat16,
    torch.int64,
    torch.uint8,
    torch.bool,
    torch.complex64,
)


@fuzz_settings(80)
@given(data=st.data())
def test_wrong_shapes_dtypes_keys_and_values(ckpt: Ckpt, data: st.DataObject) -> None:
    """Each tensor kept, reshaped, cast, dropped, or given a NaN or inf, and keys added: the message
    lists exactly the keys of each kind."""
    tensors = {k: v.clone() for k, v in ckpt.tensors.items()}
    expected: dict[str, list[str]] = {k: [] for k in ("missing", "unexpected", "shape", "dtype", "values")}
    for key, tensor in ckpt.tensors.items():
        kind = data.draw(st.sampled_from(["keep", "keep", "keep", "reshape", "cast", "drop", "non_finite"]))
        if kind == "reshape":
            shape = tuple(data.draw(st.lists(st.integers(0, 5), max_size=3)))
            if shape != tuple(tensor.shape):
                tensors[key] = torch.zeros(shape, dtype=tensor.dtype)
                expected["shape"].append(f"{key}: checkpoint {shape} vs model {tuple(tensor.shape)}")
        elif kind == "cast":
            dtype = data.draw(st.sampled_from(_DTYPES))
            if dtype != tensor.dtype:
                tensors[key] = tensor.to(dtype)
                expected["dtype"].append(f"{key}: checkpoint {dtype} vs model {tensor.dtype}")
        elif kind == "drop":
            del tensors[key]
            expected["missing"].append(key)
        elif kind == "non_finite" and tensor.is_floating_point():
            tensors[key].view(-1)[data.draw(st.integers(0, tensor.numel() - 1))] = data.draw(
                st.sampled_from([float("nan"), float("inf"), float("-inf")])
            )
            expected["values"].append(key)
    for key in data.draw(
        st.lists(st.sampled_from(["head.extra", "encoder.2.weight", "other.w"]), unique=True)
    ):
        tensors[key] = torch.ones(2)
        expected["unexpected"].append(key)
    try:
        ckpt.write_weights(save(tensors, metadata={"format": FORMAT}), fix_sha=True)
        error = try_load(ckpt)
    finally:
        ckpt.restore()
    labels = {
        "missing": "missing",
        "unexpected": "unexpected",
        "shape": "shape mismatch",
        "dtype": "dtype mismatch",
        "values": "non-finite values",
    }
    if not any(expected.values()):
        assert error is None, error
        return
    assert error is not None and str(error).startswith(f"{ckpt.work}: checkpoint does not fit the model")
    for kind, items in expected.items():
        if items:
            assert f"{labels[kind]} ({len(items)}): {', '.join(sorted(items))}" in str(error), error
        else:
            assert f"{labels[kind]} (" not in str(error), error


def test_missing_weights_and_config(ckpt: Ckpt) -> None:
    try:
        ckpt.weights_path.unlink()
        assert f"{ckpt.work}: {WEIGHTS_FILE} is missing" in str(try_load(ckpt))
        ckpt.config_path.unlink()
        assert f"{ckpt.config_path}: cannot read checkpoint config" in str(try_load(ckpt))
    finally:
        ckpt.restore()


# ---------------------------------------------------------------------------------------------
# Pickles disguised as model.safetensors


class _TouchOnUnpickle:
    """Unpickling this calls ``open(path, "w")``: the file at ``path`` exists iff something unpickled it."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self) -> tuple:
        return (open, (self.path, "w"))


def _pickle_payload(kind: str, marker: Path) -> bytes:
    """A state dict whose value runs code when unpickled, as ``pickle`` or as ``torch.save`` writes it."""
    state = {"head.weight": _TouchOnUnpickle(marker)}
    if kind.startswith("pickle"):
        return pickle.dumps(state, protocol=int(kind.removeprefix("pickle")))
    buffer = io.BytesIO()
    torch.save(state, buffer, _use_new_zipfile_serialization=kind == "torch_zip")
    return buffer.getvalue()


def _unpickle(kind: str, payload: bytes) -> None:
    """What a careless loader would do with the payload (only the test does this, to prove it works)."""
    if kind.startswith("pickle"):
        pickle.loads(payload)
    else:
        torch.load(io.BytesIO(payload), weights_only=False)


PAYLOADS = ("pickle0", "pickle2", "pickle4", "pickle5", "torch_zip", "torch_legacy")


@pytest.mark.parametrize("kind", PAYLOADS)
def test_pickle_renamed_to_safetensors_is_refused_without_unpickling(
    ckpt: Ckpt, tmp_path: Path, kind: str
) -> None:
    control = tmp_path / "control-marker"
    _unpickle(kind, _pickle_payload(kind, control))
    assert control.exists(), "the payload must run code when unpickled, else this test proves nothing"

    marker = tmp_path / "marker"
    payload = _pickle_payload(kind, marker)
    try:
        for fix_sha in (False, True):
            ckpt.write_weights(payload, fix_sha)
            error = try_load(ckpt)
            expect = "not a valid safetensors file" if fix_sha else "contents do not match the sha256"
            assert error is not None and f"{ckpt.weights_path}: {expect}" in str(error)
            assert not marker.exists(), "loading the checkpoint unpickled its weights"
    finally:
        ckpt.restore()


# ---------------------------------------------------------------------------------------------
# The viewer's loader: a real BevLM checkpoint on the tiny LLM


@dataclass(frozen=True)
class ViewerCkpt:
    llm: LoadedLlm
    pristine: Path
    work: Path
    meta: dict

    def __repr__(self) -> str:  # hypothesis prints the fixtures of a failing case
        return f"ViewerCkpt(work={self.work})"


@pytest.fixture(scope="module")
def viewer_ckpt(tmp_path_factory: pytest.TempPathFactory) -> ViewerCkpt:
    llm = load_llm(TinySpec())
    config = tiny_preset().model
    torch.manual_seed(3)
    model = build_bevlm(config, llm)
    root = tmp_path_factory.mktemp("viewer_checkpoint")
    pristine = save_checkpoint(
        root / "pristine", model.trainable_modules(), config={"model": config}, llm=llm
    )
    work = root / "work"
    shutil.copytree(pristine, work)
    return ViewerCkpt(llm, pristine, work, json.loads((pristine / CONFIG_FILE).read_text()))


def try_viewer_load(viewer_ckpt: ViewerCkpt) -> ModelLoadError | None:
    on_disk = tree_digest(viewer_ckpt.work)
    try:
        models = load_models(viewer_ckpt.llm, {BASELINE: viewer_ckpt.work})
    except ModelLoadError as e:
        assert f"{viewer_ckpt.work}" in str(e), e
        error = e
    else:
        assert models.models[BASELINE].source == viewer_ckpt.work
        error = None
    assert tree_digest(viewer_ckpt.work) == on_disk
    if currently_in_test_context():
        event("refused" if error else "loaded")
    return error


# Model-config leaves that keep sizes small: the fuzzing must not ask torch for gigabytes.
_SMALL_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-2, 9),
    st.floats(-2, 2) | st.just(float("nan")),
    TEXT,
    st.just([]),
    st.just({}),
)


@fuzz_settings(30)
@given(data=st.data())
def test_viewer_refuses_bad_checkpoints_with_their_name(viewer_ckpt: ViewerCkpt, data: st.DataObject) -> None:
    meta = viewer_ckpt.meta
    edited = data.draw(json_edits(meta, _SMALL_VALUES))
    config_path = viewer_ckpt.work / CONFIG_FILE
    try:
        config_path.write_text(json.dumps(edited))
        error = try_viewer_load(viewer_ckpt)
    finally:
        config_path.write_text(json.dumps(meta, indent=2) + "\n")
    if error is not None:
        assert str(error).startswith((f"--{BASELINE} {viewer_ckpt.work}: ", f"{viewer_ckpt.work}")), error


def test_viewer_refuses_a_disguised_pickle(viewer_ckpt: ViewerCkpt, tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    weights = viewer_ckpt.work / WEIGHTS_FILE
    config_path = viewer_ckpt.work / CONFIG_FILE
    payload = _pickle_payload("torch_zip", marker)
    try:
        weights.write_bytes(payload)
        config_path.write_text(json.dumps({**viewer_ckpt.meta, "weights_sha256": sha256(payload)}))
        error = try_viewer_load(viewer_ckpt)
    finally:
        shutil.copy2(viewer_ckpt.pristine / WEIGHTS_FILE, weights)
        shutil.copy2(viewer_ckpt.pristine / CONFIG_FILE, config_path)
    assert (
        error is not None
        and f"--{BASELINE} {viewer_ckpt.work}: {weights}: not a valid safetensors" in str(error)
    )
    assert not marker.exists()
    assert try_viewer_load(viewer_ckpt) is None  # restored


# ---------------------------------------------------------------------------------------------
# No code from data: the project's own sources


# Names whose use would run code from a file or string: pickle and its relatives, torch's pickle-based
# loaders, builtins that execute text. Matched on code tokens, so docstrings saying "never pickle" pass.
_FORBIDDEN_NAMES = re.compile(r"(?i).*pickle.*|dill|marshal|shelve|joblib|cloudpickle")
_FORBIDDEN_CALLS = {"eval", "exec", "compile", "__import__"}
_TORCH_LOADERS = {("torch", "load"), ("jit", "load"), ("hub", "load"), ("serialization", "load")}
# Vetted uses, each with the reason: (file, line text) -> why it is safe.
_ALLOWED: dict[tuple[str, str], str] = {}


def _source_files() -> list[Path]:
    files = sorted((REPO / "app").rglob("*.py")) + sorted((REPO / "model").rglob("*.py"))
    return [*files, REPO / "serve.py"]


def _forbidden_uses(path: Path, root: Path) -> list[str]:
    """``relative path:line: text`` of each forbidden use in ``path`` that is not vetted."""
    source = path.read_text(encoding="utf-8")
    code = [
        t
        for t in tokenize.generate_tokens(io.StringIO(source).readline)
        if t.type in (tokenize.NAME, tokenize.OP)
    ]
    rel = str(path.relative_to(root))
    uses = []
    for i, token in enumerate(code):
        name = token.string
        before = code[i - 1].string if i > 0 else ""
        after = code[i + 1].string if i + 1 < len(code) else ""
        owner = code[i - 2].string if before == "." and i > 1 else ""
        forbidden = token.type == tokenize.NAME and (
            bool(_FORBIDDEN_NAMES.fullmatch(name))
            or (name in _FORBIDDEN_CALLS and before != "." and after == "(")  # not module.eval()
            or (owner, name) in _TORCH_LOADERS
            or (name == "weights_only" and after == "=")
        )
        if forbidden and (rel, token.line.strip()) not in _ALLOWED:
            uses.append(f"{rel}:{token.start[0]}: {token.line.strip()}")
    return uses


def test_no_pickle_torch_load_eval_or_exec_in_the_sources() -> None:
    files = _source_files()
    assert len(files) > 40 and all(f.is_file() for f in files)
    uses = [use for path in files for use in _forbidden_uses(path, REPO)]
    assert uses == [], "code that could run what a file holds:\n" + "\n".join(uses)


def test_the_source_scan_finds_what_it_looks_for(tmp_path: Path) -> None:
    """The scanner itself: each forbidden use is found, the harmless look-alikes are not."""
    bad = [
        "import pickle",
        "from pickle import loads",
        "x = torch.load(path)",
        "m = torch.jit.load(path)",
        "y = eval(text)",
        "exec(code)",
        "np.load(path, allow_pickle=True)",
        "torch.load(path, weights_only=False)",
        "import marshal",
    ]
    good = [
        '"""never pickle: only safetensors"""',
        "model.eval()",
        "# eval(",
        "self.load(path)",
        "evaluate(x)",
    ]
    for i, line in enumerate(bad + good):
        path = tmp_path / f"case{i}.py"
        path.write_text(line + "\n")
        found = _forbidden_uses(path, tmp_path)
        assert bool(found) == (line in bad), (line, found)
