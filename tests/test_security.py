"""Security of the viewer: it listens on loopback unless told otherwise and warns when exposed; no
scene name, sample index or path from a request, a table or a QA file reads outside the dataroot;
user, data and model text is escaped in the chat and the report; checkpoints load only as
safetensors; nothing evaluates or unpickles."""

from __future__ import annotations

import ast
import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_fuzz_question import REPORT_TAGS, Rendered, check_chat_markdown
from test_session import YES_NO_Q, TinySplit, make_backend, write_tiny_checkpoint, write_tiny_split

import serve
from app.config import DEFAULT_HOST, EXPOSED_ADVICE, ServeConfig, is_loopback, resolve_dataset
from app.models import BASELINE, DISTILLED, load_models
from app.session import Backend, SessionError, read_split
from model.assemble import ModelLoadError, build_bevlm
from model.data.drivelm import load_drivelm
from model.data.sample import DataError
from model.lm.checkpoint import save_checkpoint
from model.lm.llm import TinySpec, load_llm
from model.train.config import tiny_preset

REPO = Path(__file__).resolve().parents[1]
EVIL_SCENE = '<script>alert("scene")</script>[x](javascript:alert(1))'
EVIL_DESCRIPTION = "<img src=x onerror=alert(1)> www.evil.example"
EVIL_TRUTH = "<b onmouseover=alert(1)>Yes.</b> ![p](http://evil.example/p.png)"


@pytest.fixture(scope="module")
def llm():
    return load_llm(TinySpec())


@pytest.fixture(scope="module")
def evil_split(tmp_path_factory) -> TinySplit:
    """A tiny split whose first scene's name and description, and every QA answer, are injections; its
    QA file's image paths point outside the dataroot (at a real image there)."""
    root = tmp_path_factory.mktemp("evil_split")
    split = write_tiny_split(root / "data", scenes=2, samples_per_scene=2)
    outside = root / "outside.jpg"
    cv2.imwrite(str(outside), np.full((90, 160, 3), 255, np.uint8))
    scene_table = split.paths.dataroot / split.paths.version / "scene.json"
    rows = json.loads(scene_table.read_text())
    rows[0]["name"], rows[0]["description"] = EVIL_SCENE, EVIL_DESCRIPTION
    scene_table.write_text(json.dumps(rows))
    assert split.paths.drivelm is not None
    raw = json.loads(split.paths.drivelm.read_text())
    for scene in raw.values():
        for frame in scene["key_frames"].values():
            frame["image_paths"] = {"CAM_FRONT": str(outside), "CAM_BACK": "../outside.jpg"}
            for items in frame["QA"].values():
                for item in items:
                    item["A"] = EVIL_TRUTH
    split.paths.drivelm.write_text(json.dumps(raw))
    load_drivelm(split.paths.drivelm)  # still a valid file
    names = [EVIL_SCENE, *split.scene_names[1:]]
    return TinySplit(split.paths, names, split.samples)


@pytest.fixture(scope="module")
def evil_backend(evil_split, llm) -> Iterator[Backend]:
    b = make_backend(evil_split, llm)
    yield b
    b.close()


# ---------------------------------------------------------------------------------------------
# Listening


def test_default_host_is_loopback():
    assert DEFAULT_HOST == "127.0.0.1" and ServeConfig().host == DEFAULT_HOST
    assert serve.parse_args([]).host == DEFAULT_HOST
    assert serve.parse_args(["--host", "0.0.0.0"]).host == "0.0.0.0"


HOSTS = [("0.0.0.0", True), ("::", True), ("192.168.1.20", True), ("127.0.0.1", False), ("localhost", False),
         ("::1", False)]  # fmt: skip


@pytest.mark.parametrize(("host", "warned"), HOSTS)
def test_exposed_hosts_are_warned_about(host, warned, tmp_path, capsys):
    # The warning comes first, before anything loads; the missing dataroot then stops the start.
    assert serve.main(["--host", host, "--dataroot", str(tmp_path / "none")]) == 2
    lines = capsys.readouterr().err.splitlines()
    warnings = [line for line in lines if line.startswith("warning: --host")]
    assert len(warnings) == (1 if warned else 0), lines
    # viser has no hook for an access secret: the warning comes with how to show a demo safely instead.
    assert lines.count(f"advice: {EXPOSED_ADVICE}") == (1 if warned else 0), lines
    if warned:
        assert "not a loopback address" in warnings[0] and host in warnings[0]
        assert "SSH tunnel" in EXPOSED_ADVICE and "reverse proxy" in EXPOSED_ADVICE
    assert is_loopback(host) is not warned


def test_the_readme_says_how_to_show_a_demo_safely():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("**Showing a demo on a LAN.**") :].split("\n\n", 2)
    advice = "\n\n".join(section[:2])
    assert "ssh -N -L 8080:127.0.0.1:8080" in advice and "reverse proxy" in advice and "websockets" in advice


def _listening_addresses(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} write them) of the sockets listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            address, port_hex = fields[1].rsplit(":", 1)
            if int(port_hex, 16) == port and fields[3] == "0A":  # 0A: LISTEN
                found.append(address)
    return found


def test_the_server_listens_on_loopback_only(evil_split, tmp_path, capsys):
    config = ServeConfig(
        dataroot=evil_split.paths.dataroot, llm="tiny", port=0,
        baseline=write_tiny_checkpoint(tmp_path / "b"), distilled=write_tiny_checkpoint(tmp_path / "d"),
    )  # fmt: skip
    server, backend = serve.start(config)
    try:
        addresses = _listening_addresses(server.get_port())
        assert addresses == ["0100007F"], addresses  # 127.0.0.1, and nothing on IPv6
    finally:
        server.stop()
        backend.close()
    assert "warning: --host" not in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Paths


@pytest.mark.parametrize(
    "name", ["../scene-0002", "/etc/passwd", "scene-0002/../scene-0002", "", "x" * 100_000]
)
def test_scene_names_are_looked_up_never_used_as_paths(evil_backend, name):
    session = evil_backend.new_session()
    with pytest.raises(SessionError, match="no scene named") as caught:
        session.open_scene(name)
    assert len(str(caught.value)) < 400  # a 100 kB name is not echoed back whole


@pytest.mark.parametrize("index", [-1, 2, 10**30, "1", "../1", 1.5, True, None])
def test_sample_indices_must_be_in_range_integers(evil_backend, evil_split, index):
    session = evil_backend.new_session()
    session.open_scene(evil_split.scene_names[1])
    with pytest.raises(SessionError, match="outside 0..1"):
        session.select_sample(index)
    assert session.index == 0


@pytest.mark.parametrize("value", ["../baseline", "/etc/passwd", "BOTH"])
def test_model_choice_is_an_enum(evil_backend, value):
    with pytest.raises(SessionError, match="unknown model choice"):
        evil_backend.new_session().set_model_choice(value)


def test_only_the_tables_images_inside_the_dataroot_are_read(evil_split, monkeypatch):
    """The QA file's image paths point outside (absolute and ../); the viewer never opens them: it reads
    the cameras the nuScenes tables name, all under the dataroot."""
    read: list[Path] = []
    imread = cv2.imread

    def spy(path, *args):
        read.append(Path(path))
        return imread(path, *args)

    monkeypatch.setattr(cv2, "imread", spy)
    backend = make_backend(evil_split)  # its own: nothing cached yet, so every image is read here
    session = backend.new_session()
    for name in evil_split.scene_names:
        session.open_scene(name)
        for i in range(session.num_samples):
            session.select_sample(i)
            session.set_model_choice("both")
            assert session.ask("What is behind?", with_faithfulness=False).ok
    session.export_report()
    backend.close()
    root = evil_split.paths.dataroot.resolve()
    assert read and all(p.resolve().is_relative_to(root) for p in read), read
    assert all(p.parts[-3] == "samples" for p in read)


@pytest.mark.parametrize("filename", ["../outside.jpg", "/etc/passwd", "samples/../../outside.jpg"])
def test_table_paths_leaving_the_dataroot_refuse_to_start(tmp_path, filename, capsys):
    split = write_tiny_split(tmp_path / "data", scenes=1, samples_per_scene=1)
    table = split.paths.dataroot / split.paths.version / "sample_data.json"
    rows = json.loads(table.read_text())
    rows[0]["filename"] = filename
    table.write_text(json.dumps(rows))
    argv = ["--dataroot", str(split.paths.dataroot), "--llm", "tiny",
            "--baseline", str(tmp_path / "b"), "--distilled", str(tmp_path / "d")]  # fmt: skip
    # The checkpoints are missing too, but the data is read first.
    paths = resolve_dataset(split.paths.dataroot, None, None)
    with pytest.raises(DataError, match="filename.*relative to the dataroot"):
        read_split(paths)
    assert serve.main(argv) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: --") and "sample_data" in err[0], err


# ---------------------------------------------------------------------------------------------
# Escaping


def test_injected_scene_text_and_ground_truth_are_escaped(evil_backend, evil_split):
    session = evil_backend.new_session()
    view = session.open_scene(EVIL_SCENE)
    assert view.scene.description == EVIL_DESCRIPTION
    session.set_model_choice("both")
    result = session.ask(YES_NO_Q, with_faithfulness=False)
    assert result.ok and result.ground_truth == EVIL_TRUTH
    check_chat_markdown(session.conversation_markdown(), [YES_NO_Q, EVIL_TRUTH])

    from app.panels import _sample_markdown

    check_chat_markdown(_sample_markdown(view), [EVIL_SCENE, EVIL_DESCRIPTION])

    document = session.export_report()
    rendered = Rendered(document)
    assert set(rendered.tags) <= REPORT_TAGS | {"img", "div", "figure", "figcaption"}, rendered.tags
    assert "script" not in rendered.tags and not rendered.comments
    assert all(not name.startswith("on") for name, _ in rendered.attrs)
    assert all(v.startswith("data:image/") for k, v in rendered.attrs if k == "src")
    assert EVIL_SCENE in rendered.text and EVIL_TRUTH in rendered.text
    assert "content=\"default-src 'none'" in document  # and the browser is told to run nothing


# ---------------------------------------------------------------------------------------------
# Checkpoints and deserialisation


def test_checkpoints_load_as_safetensors_only(llm, tmp_path, monkeypatch):
    config = tiny_preset().model
    torch.manual_seed(3)
    saved = build_bevlm(config, llm)
    good = save_checkpoint(tmp_path / "good", saved.trainable_modules(), config={"model": config}, llm=llm)

    def no_unpickling(*args, **kwargs):
        raise AssertionError("torch.load was called")

    monkeypatch.setattr(torch, "load", no_unpickling)
    models = load_models(llm, {BASELINE: good})
    assert torch.equal(models.models[BASELINE].model.projector.fc1.weight, saved.projector.fc1.weight)

    pickled = tmp_path / "model.pt"
    pickled.write_bytes(b"\x80\x04K\x01.")  # a pickle: never opened
    with pytest.raises(ModelLoadError, match="never pickled files"):
        load_models(llm, {DISTILLED: pickled})
    swapped = tmp_path / "swapped"
    swapped.mkdir()
    (swapped / "config.json").write_text((good / "config.json").read_text())
    (swapped / "model.pt").write_bytes(b"\x80\x04K\x01.")
    with pytest.raises(ModelLoadError, match="model.safetensors is missing"):
        load_models(llm, {DISTILLED: swapped})


UNSAFE_CALLS = {"eval", "exec", "compile", "__import__"}
UNSAFE_ATTRIBUTES = {
    ("pickle", "load"), ("pickle", "loads"), ("pickle", "Unpickler"), ("torch", "load"),
    ("marshal", "loads"), ("marshal", "load"), ("yaml", "load"), ("shelve", "open"), ("dill", "load"),
    ("dill", "loads"), ("np", "load"), ("numpy", "load"),
}  # fmt: skip


def test_no_eval_or_unpickling_anywhere():
    """The server's code never evaluates text or unpickles (numpy's load can unpickle too)."""
    found = []
    files = [REPO / "serve.py", *sorted((REPO / "app").glob("*.py")), *sorted((REPO / "model").rglob("*.py"))]
    for path in files:
        where = path.relative_to(REPO)
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            called = isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
            if called and node.func.id in UNSAFE_CALLS:
                found.append(f"{where}:{node.lineno} {node.func.id}()")
            attribute = isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
            if attribute and (node.value.id, node.attr) in UNSAFE_ATTRIBUTES:
                found.append(f"{where}:{node.lineno} {node.value.id}.{node.attr}")
            if isinstance(node, ast.ImportFrom) and node.module in ("pickle", "marshal", "shelve", "dill"):
                found.append(f"{where}:{node.lineno} from {node.module} import")
    assert not found, found
