"""Fuzzing the configuration loader (``retinject.config.load_config``): random TOML documents built from the
schema's own sections and keys with values of every TOML type, random bytes, and random ``--set`` overrides.

Property: every input either loads into a valid ``Config`` or raises ``ConfigError`` (a one-line message
naming what is wrong); never another exception, never a hang. Examples are bounded (``max_examples``) so the
file stays fast on the loaded 2-core machine."""
from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from retinject.config import SCHEMA, ConfigError, load_config

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                              HealthCheck.function_scoped_fixture])
KEYS = [(sec, k.name) for sec, keys in SCHEMA.items() for k in keys]
_key_names = st.sampled_from(KEYS)


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def _fmt_float(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    r = repr(x)
    return r if ("." in r or "e" in r) else r + ".0"


scalar = st.one_of(
    st.integers(min_value=-(10 ** 30), max_value=10 ** 30).map(str),   # beyond 64 bit too
    st.floats(allow_nan=True, allow_infinity=True).map(_fmt_float),
    st.booleans().map(lambda b: "true" if b else "false"),
    st.text(max_size=20).map(_toml_str),
    st.sampled_from(["1979-05-27T07:32:00Z", "07:32:00", "1979-05-27"]),
)
value = st.recursive(scalar, lambda inner: st.one_of(
    st.lists(inner, max_size=5).map(lambda xs: "[" + ", ".join(xs) + "]"),
    st.dictionaries(st.sampled_from(["a", "b", "x"]), inner, max_size=3).map(
        lambda d: "{" + ", ".join(f"{k} = {v}" for k, v in d.items()) + "}"),
), max_leaves=8)


@st.composite
def toml_docs(draw):
    """A TOML document: mostly real sections/keys (so the validators are reached), some unknown ones."""
    entries = draw(st.lists(st.tuples(_key_names, value), max_size=8))
    extra = draw(st.lists(st.tuples(st.sampled_from(["warp", "control", "can"]), st.sampled_from(["nope", "x1"]),
                                    value), max_size=2))
    by_sec: dict[str, dict[str, str]] = {}
    for (sec, key), v in entries:
        by_sec.setdefault(sec, {})[key] = v
    for sec, key, v in extra:
        by_sec.setdefault(sec, {})[key] = v
    return "\n".join(f"[{sec}]\n" + "\n".join(f"{k} = {v}" for k, v in kv.items()) for sec, kv in by_sec.items()) + "\n"


def _load_only_config_errors(path) -> None:
    try:
        cfg = load_config(path)
    except ConfigError as e:
        msg = str(e)
        assert msg and "\n" not in msg.strip() or "TOML" in msg, msg
        return
    # a valid configuration: every value passed its key's checks
    for sec, keys in SCHEMA.items():
        for k in keys:
            v = getattr(getattr(cfg, sec), k.name)
            if k.type in (int, float):
                assert isinstance(v, k.type) and not isinstance(v, bool) and v == v
                assert k.lo is None or v >= k.lo
                assert k.hi is None or v <= k.hi


@SETTINGS
@given(doc=toml_docs())
def test_random_toml_documents_load_or_raise_config_error(tmp_path, doc):
    p = tmp_path / "c.toml"
    p.write_text(doc, encoding="utf-8")
    _load_only_config_errors(p)


@SETTINGS
@given(data=st.binary(max_size=2000))
def test_random_bytes_as_config_file(tmp_path, data):
    p = tmp_path / "c.toml"
    p.write_bytes(data)
    _load_only_config_errors(p)


@SETTINGS
@given(doc=toml_docs(), cut=st.integers(min_value=0, max_value=400))
def test_truncated_config_files(tmp_path, doc, cut):
    p = tmp_path / "c.toml"
    p.write_text(doc[:cut], encoding="utf-8")
    _load_only_config_errors(p)


@SETTINGS
@given(key=_key_names, v=st.one_of(value, st.text(max_size=30)))
def test_random_overrides(key, v):
    sec, name = key
    try:
        load_config(overrides=[f"{sec}.{name}={v}"])
    except ConfigError:
        pass


def test_huge_integer_for_a_float_key_is_a_config_error():
    """A TOML integer beyond float range (tomllib accepts arbitrary size) once raised OverflowError."""
    import pytest

    with pytest.raises(ConfigError, match="control.v_max_mm_s"):
        load_config(overrides=["control.v_max_mm_s=1" + "0" * 400])
    with pytest.raises(ConfigError, match=r"robot.kinematics\[0\]\[0\]"):
        load_config(overrides=["robot.kinematics=[[1" + "0" * 400 + ", 0.0], [0.0, 0.0], [0.7, 1.0]]"])
