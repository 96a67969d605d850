"""Bad input on the question path, fuzzed: empty, whitespace, huge, control characters, markdown and
HTML injection, non-UTF-8 bytes and unpaired surrogates go through ``Session.ask`` with the tiny LLM.
Each gets a clear refusal or an answer; the chat markdown and the HTML report render every piece of
user (and model) text as text; the dataroot is never written; the backend keeps answering."""

from __future__ import annotations

import html.parser
import re
import unicodedata
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from markdown_it import MarkdownIt
from test_fuzz_data import tree_digest
from test_session import YES_NO_Q, TinySplit, make_backend, write_tiny_split

from app.chat import MAX_QUESTION_CHARS, Conversation, escape_markdown
from app.report import ModelAnswer, ReportEntry, build_report
from app.session import Backend, Session, TurnStatus

# viser renders markdown with remark-gfm and passes raw HTML through unsanitised; CommonMark with raw
# HTML on plus the GFM tables and strikethrough is the closest Python renderer.
MARKDOWN = MarkdownIt("commonmark", {"html": True}).enable(["table", "strikethrough"])
WORD_JOINER = "\u2060"
BIDI_CONTROLS = set("\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")
# What remark-gfm's autolink-literal transform links in text nodes (after escapes are resolved).
AUTOLINK_LITERAL = re.compile(r"(?i)(https?://|www(?=\.))[-.A-Za-z0-9_]+|[-.A-Za-z0-9_+]+@[-A-Za-z0-9_]+\.")

INJECTIONS = [
    "<script>alert(1)</script>",
    "<img src=x onerror=alert(1)>",
    "</p><iframe src=//evil>",
    "<!-- hidden -->",
    "<style>*{display:none}</style>",
    "[click](javascript:alert(1))",
    "![pixel](http://evil.example/p.png)",
    "[ref]: http://evil.example",
    "<http://evil.example>",
    "http://evil.example/x?y=1",
    "www.evil.example",
    "mail@evil.example",
    "&lt;b&gt;",
    "&#60;script&#62;",
    "&amp;",
    "# heading",
    "\n===\n",
    "\n- item\n",
    "1. item",
    "| a | b |\n|---|---|\n| c | d |",
    "`code`",
    "```\nfence\n```",
    "***",
    "~~struck~~",
    "**bold** _em_",
    "> quote",
    "    indented code",
    "\\",
    "$x^2$",
    "\u202eevil\u202c",
    "\x00",
    "\x1b[31mred",
    "\r\n",
    "\u2028",
    "\x85",
    "\ud800",
    "\udfff",
    "\t",
]

# Any character at all, unpaired surrogates and controls included.
ANY_CHAR = st.characters(exclude_categories=())
QUESTIONS = st.one_of(
    st.text(ANY_CHAR, max_size=60),
    st.lists(st.one_of(st.sampled_from(INJECTIONS), st.text(ANY_CHAR, max_size=8)), max_size=8).map("".join),
    st.sampled_from(["", " ", "\n\t \r", "\x00\x01\x7f", "\u2028\u2029", "\u200e\u202e"]),
)


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> TinySplit:
    return write_tiny_split(tmp_path_factory.mktemp("fuzz_split"), scenes=1, samples_per_scene=2)


@pytest.fixture(scope="module")
def digest_before(split) -> dict[str, str]:
    """The dataroot as it was before any question was asked."""
    return tree_digest(split.paths.dataroot)


@pytest.fixture(scope="module")
def backend(split, digest_before) -> Iterator[Backend]:
    b = make_backend(split)
    yield b
    b.close()


@pytest.fixture(scope="module")
def session(backend) -> Session:
    s = backend.new_session()
    s.open_scene(backend.scene_names()[0])
    s.set_model_choice("distilled")
    return s


def visible(text: str) -> str:
    """The characters a question keeps: whitespace, controls and bidi controls out, surrogates as U+FFFD."""
    out = []
    for c in text:
        if unicodedata.category(c) == "Cs":
            out.append("\ufffd")
        elif not (c.isspace() or unicodedata.category(c) == "Cc" or c in BIDI_CONTROLS):
            out.append(c)
    return "".join(out)


class Rendered(html.parser.HTMLParser):
    """Tags, attributes and text of an HTML fragment or document."""

    def __init__(self, document: str) -> None:
        super().__init__(convert_charrefs=True)
        self.tags: list[str] = []
        self.attrs: list[tuple[str, str | None]] = []
        self.texts: list[str] = []
        self.comments: list[str] = []
        self.feed(document)
        self.close()

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.attrs.extend(attrs)

    def handle_startendtag(self, tag, attrs):
        self.handle_starttag(tag, attrs)

    def handle_data(self, data):
        self.texts.append(data)

    def handle_comment(self, data):
        self.comments.append(data)

    @property
    def text(self) -> str:
        return "".join(self.texts)


def check_chat_markdown(markdown: str, shown_texts: list[str]) -> None:
    """The chat renders to paragraphs of plain text with our own emphasis, nothing else: no link, image,
    raw tag or comment from user or model text, no autolink, and every text shows as itself."""
    rendered = Rendered(MARKDOWN.render(markdown))
    assert set(rendered.tags) <= {"p", "strong", "em", "hr", "br"}, (markdown, rendered.tags)
    assert not rendered.attrs and not rendered.comments, markdown
    text = rendered.text.replace(WORD_JOINER, "")
    for shown in shown_texts:
        assert " ".join(visible_keep_spaces(shown).split()) in text, (shown, text)
    for node in rendered.texts:
        assert not AUTOLINK_LITERAL.search(node), node


def visible_keep_spaces(text: str) -> str:
    return "".join(
        "\ufffd" if unicodedata.category(c) == "Cs" else ("" if c in BIDI_CONTROLS else c)
        for c in text
        if c.isspace() or unicodedata.category(c) != "Cc"
    )


# ---------------------------------------------------------------------------------------------


@settings(
    max_examples=200,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(question=QUESTIONS)
def test_any_question_gets_an_answer_or_a_clear_refusal(backend, session, question):
    before = len(session.conversation.turns)
    result = session.ask(question, with_faithfulness=False)
    kept = visible(question)
    if not kept:
        assert result.status is TurnStatus.INVALID and result.message == "type a question first"
        assert len(session.conversation.turns) == before
        return
    assert result.status is TurnStatus.OK, (question, result.message)
    # One line, nothing unshowable, every visible character kept in order.
    assert result.question == " ".join(result.question.split())
    assert visible(result.question) == kept
    assert not any(unicodedata.category(c) in ("Cc", "Cs") or c in BIDI_CONTROLS for c in result.question)
    result.question.encode("utf-8")  # what viser and the report send
    turn = session.conversation.turns[-1]
    assert turn.question == result.question and turn.sample_token == session.sample_token
    check_chat_markdown(
        Conversation(turns=[turn]).to_markdown(), [result.question, *(r.text for r in turn.replies)]
    )


@settings(max_examples=40, deadline=None, derandomize=True)
@given(extra=st.integers(min_value=1, max_value=100_000))
def test_oversized_questions_are_refused_with_the_limit(session, extra):
    before = len(session.conversation.turns)
    result = session.ask("Is there a car? " + "x" * (MAX_QUESTION_CHARS + extra))
    assert result.status is TurnStatus.INVALID and f"the limit is {MAX_QUESTION_CHARS}" in result.message
    assert len(result.question) <= 200  # the refusal does not echo 100 kB back
    assert len(session.conversation.turns) == before


@settings(max_examples=120, deadline=None, derandomize=True)
@given(raw=st.one_of(st.binary(max_size=40), st.text(max_size=30).map(lambda t: t.encode("utf-8"))))
def test_bytes_must_be_utf8(session, raw):
    result = session.ask(raw, with_faithfulness=False)
    try:
        decoded = raw.decode("utf-8")
    except UnicodeDecodeError:
        assert result.status is TurnStatus.INVALID and "not UTF-8 text" in result.message
        return
    assert result.status is (TurnStatus.OK if visible(decoded) else TurnStatus.INVALID), result.message
    if result.ok:
        assert visible(result.question) == visible(decoded)


def test_non_text_is_refused(session):
    for value in (None, 42, ["Is there a car?"], {"q": 1}):
        result = session.ask(value)  # type: ignore[arg-type]
        assert result.status is TurnStatus.INVALID and result.message == "the question must be text"


@settings(max_examples=400, deadline=None, derandomize=True)
@given(text=QUESTIONS)
def test_escaped_markdown_renders_as_the_text_itself(text):
    escaped = escape_markdown(text)
    assert "\n" not in escaped
    rendered = Rendered(MARKDOWN.render(f"**Q:** {escaped}"))
    assert rendered.tags in (["p", "strong"],), (text, rendered.tags)
    assert not rendered.attrs and not rendered.comments
    shown = " ".join(rendered.text.replace(WORD_JOINER, "").split())
    # Word joiners are invisible either way (the escaping adds them, the text may hold them).
    assert shown == " ".join(f"Q: {visible_keep_spaces(text)}".replace(WORD_JOINER, "").split())
    for node in rendered.texts:
        assert not AUTOLINK_LITERAL.search(node), node


REPORT_TAGS = {"html", "head", "meta", "title", "style", "body", "h1", "section", "h2", "p", "code", "strong"}


@settings(max_examples=200, deadline=None, derandomize=True)
@given(question=QUESTIONS, answer=QUESTIONS, truth=QUESTIONS, scene=QUESTIONS, token=QUESTIONS)
def test_report_shows_every_text_as_text(question, answer, truth, scene, token):
    entry = ReportEntry(
        question=question,
        scene_name=scene,
        sample_token=token,
        camera_images={},
        answers=(ModelAnswer("distilled", answer, correct=True),),
        ground_truth=truth,
    )
    document = build_report([entry])
    document.encode("utf-8")  # the download is UTF-8
    rendered = Rendered(document)
    assert set(rendered.tags) <= REPORT_TAGS, rendered.tags
    assert "script" not in rendered.tags and not rendered.comments
    assert all(not name.startswith("on") for name, _ in rendered.attrs)
    for text in (question, answer, truth, scene, token):
        assert visible_keep_spaces(text).replace("\r\n", "\n").replace("\r", "\n") in rendered.text.replace(
            "\r\n", "\n"
        ).replace("\r", "\n")


def test_injections_through_the_session_are_inert_in_chat_and_report(backend):
    """The real path end to end: asked through a Session, shown in its chat and exported report."""
    s = backend.new_session()
    s.open_scene(backend.scene_names()[0])
    s.set_model_choice("both")
    asked = []
    for payload in INJECTIONS[:12]:
        result = s.ask(f"{payload} {YES_NO_Q}", with_faithfulness=False)
        assert result.ok, result.message
        asked.append(result.question)
    check_chat_markdown(s.conversation_markdown(), asked)
    check_chat_markdown(s.conversation_markdown(pending="<script>x</script> [a](b)"), [])
    rendered = Rendered(s.export_report())
    assert set(rendered.tags) <= REPORT_TAGS | {"img", "div", "figure", "figcaption"}
    srcs = [v for k, v in rendered.attrs if k == "src"]
    assert len(srcs) == 4 * len(asked)  # mosaic + two maps + their difference per turn, nothing else
    assert all(v.startswith("data:image/") for v in srcs)
    assert all(not name.startswith("on") for name, _ in rendered.attrs)
    for question in asked:
        assert question in rendered.text


def test_fuzzing_wrote_nothing_and_the_backend_still_answers(split, digest_before, backend, session):
    for question in ["", "\x00" * 50, "<script>", "x" * 100_000, b"\xff\xfe", "\ud800?"]:
        session.ask(question, with_faithfulness=False)
    assert tree_digest(split.paths.dataroot) == digest_before  # after every test in this file
    assert session.ask(YES_NO_Q).ok  # with faithfulness: the whole worker path still works
    fresh = backend.new_session()
    fresh.open_scene(backend.scene_names()[0])
    assert fresh.ask("Is the road clear?").ok
