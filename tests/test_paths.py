"""services.common.paths: a client's name becomes a path only inside its root, whatever its length or bytes."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.common.paths import MAX_COMPONENT_BYTES, MAX_NAME_CHARS, UnsafeName, bundle_root, resolve_under

SETTINGS = settings(
    max_examples=200,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


@pytest.fixture
def root(tmp_path: Path) -> Path:
    root = tmp_path / "root"
    (root / "a" / "b").mkdir(parents=True)
    (root / "inside").symlink_to(root / "a")
    (root / "out").symlink_to(tmp_path)
    (root / "a" / "up").symlink_to("../..")
    return root


def test_the_bundle_root_defaults_to_the_caches_bundles(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("ATT_CACHE_DIR", str(tmp_path))
    assert bundle_root() == bundle_root("") == tmp_path.resolve() / "bundles"
    assert bundle_root("/srv/bundles") == Path("/srv/bundles")


def test_plain_names_resolve_inside(root: Path) -> None:
    assert resolve_under(root, "a", "name") == (root / "a").resolve()
    assert resolve_under(root, "a/b", "name") == (root / "a" / "b").resolve()
    assert resolve_under(root, "inside/b", "name") == (root / "a" / "b").resolve()
    assert resolve_under(root, "not/there/yet", "name") == root.resolve() / "not" / "there" / "yet"
    assert resolve_under(root, "übung-2026.12 (v2)", "name").parent == root.resolve()


@pytest.mark.parametrize(
    "name",
    [
        "",
        "/etc",
        "//etc",
        "..",
        "../root",
        "a/../..",
        "a/./b",
        ".",
        "a//b",
        "a/",
        "a\\b",
        "a\x00b",
        "a\nb",
        "a\u202eb",  # a bidi override: shows one name, means another
        "out",
        "out/elsewhere",
        "a/up",
        "a/up/x",
        "x" * (MAX_NAME_CHARS + 1),
        "a/" + "y" * (MAX_COMPONENT_BYTES + 1),
        "a/" + "é" * (MAX_COMPONENT_BYTES // 2 + 1),  # characters fit, bytes do not
    ],
)
def test_unsafe_names_are_refused_naming_the_field(root: Path, name: str) -> None:
    with pytest.raises(UnsafeName) as err:
        resolve_under(root, name, "bundle_name")
    assert str(err.value).startswith("bundle_name: ")
    assert str(root.parent) not in str(err.value).replace(repr(name)[:60], "")


@SETTINGS
@given(name=st.text(max_size=2000))
def test_any_text_is_refused_or_stays_inside(root: Path, name: str) -> None:
    try:
        path = resolve_under(root, name, "name")
    except UnsafeName as exc:
        assert str(exc).startswith("name: ")
        assert len(str(exc)) < 400  # the name is cut, not echoed whole
        return
    assert path.is_relative_to(root.resolve()) and path != root.resolve()


_COMPONENT = st.sampled_from(["a", "b", "..", ".", "", "inside", "out", "up", "x\x00", "/", "c d"])


@SETTINGS
@given(parts=st.lists(_COMPONENT, min_size=1, max_size=8), absolute=st.booleans())
def test_composed_names_never_leave_the_root(root: Path, parts: list[str], absolute: bool) -> None:
    name = ("/" if absolute else "") + "/".join(parts)
    try:
        path = resolve_under(root, name, "name")
    except UnsafeName:
        return
    assert path.is_relative_to(root.resolve()) and path != root.resolve()
    assert ".." not in parts and not absolute


@SETTINGS
@given(name=st.binary(max_size=300))
def test_bytes_decoded_as_a_grpc_string_would_be(root: Path, name: bytes) -> None:
    """gRPC hands the servicer valid UTF-8; whatever bytes decode to, the answer is a name inside or a refusal."""
    text = name.decode("utf-8", errors="replace")
    try:
        path = resolve_under(root, text, "name")
    except UnsafeName:
        return
    assert path.is_relative_to(root.resolve())
