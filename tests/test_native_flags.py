"""The flags of the native builds: one source (vibctl.native.build.cflags), replaced by $VIBCTL_CFLAGS."""
import casadi as ca
import pytest

from vibctl.cli import main
from vibctl.native.build import CFlagsError, cflags, have_compiler, native_library
from vibctl.export.runtime import CFLAGS, _flags

needs_cc = pytest.mark.skipif(not have_compiler(), reason="no C compiler (gcc or $CC) on this machine")


def test_default_flags(monkeypatch):
    monkeypatch.delenv("VIBCTL_CFLAGS", raising=False)
    assert cflags() == cflags("default") == ("-O2",)
    assert cflags("tuned")[:2] == ("-O3", "-march=native") and cflags("tuned")[2].startswith("-DVIBCTL_CPU_")
    assert cflags("exact") == cflags("tuned") + ("-ffp-contract=off", "-fno-tree-slp-vectorize")
    assert cflags("export") == cflags("dompc") == ("-O1",)
    assert _flags(None) == CFLAGS == ("-std=c99", "-Wall", "-Wextra", "-Werror", "-O1")
    with pytest.raises(ValueError, match="kind='nope'"):
        cflags("nope")


@needs_cc
def test_environment_replaces_every_kind(monkeypatch):
    monkeypatch.setenv("VIBCTL_CFLAGS", "-O2 -fno-tree-vectorize")
    for kind in ("default", "tuned", "export", "dompc"):
        assert cflags(kind) == ("-O2", "-fno-tree-vectorize")
    assert cflags("exact") == ("-O2", "-fno-tree-vectorize", "-ffp-contract=off", "-fno-tree-slp-vectorize")  # last
    assert _flags(None) == ("-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-fno-tree-vectorize")
    monkeypatch.setenv("VIBCTL_CFLAGS", "-O3 -march=native -ffp-contract=fast")
    assert cflags()[:3] == ("-O3", "-march=native", "-ffp-contract=fast")
    assert cflags()[3].startswith("-DVIBCTL_CPU_")  # code tied to this CPU: its signature in the cache key
    monkeypatch.setenv("VIBCTL_CFLAGS", "  ")  # blank: unset
    assert cflags() == ("-O2",)


@needs_cc
def test_flags_are_part_of_the_cache_key(monkeypatch, tmp_path):
    monkeypatch.setenv("VIBCTL_CACHE", str(tmp_path))
    monkeypatch.delenv("VIBCTL_NO_CODEGEN", raising=False)
    x = ca.SX.sym("x")
    f = ca.Function("flags_probe", [x], [x * x + 1.0])
    libs = {}
    for value in ("", "-O1", "-O2 -fno-tree-vectorize", "-O2"):
        monkeypatch.setenv("VIBCTL_CFLAGS", value)
        libs[value] = native_library(f)
    assert None not in libs.values()
    assert len({libs[""], libs["-O1"], libs["-O2 -fno-tree-vectorize"]}) == 3  # another flag set: another library
    assert libs["-O2"] == libs[""]  # the same flags as the default: the same library


@pytest.mark.parametrize("value, word", [
    ("'-O2", "cannot be split"),
    ("O2", "not a compiler flag"),
    ("-O2 -ffast-math", "-ffast-math is not allowed"),
    ("-O2 -o out.so", "-o is not allowed"),
    ("-O2 -oout.so", "-oout.so is not allowed"),
    pytest.param("-march=no-such-cpu", "rejects it", marks=needs_cc),
])
def test_invalid_value_is_one_line_naming_the_variable(monkeypatch, value, word):
    monkeypatch.setenv("VIBCTL_CFLAGS", value)
    with pytest.raises(CFlagsError) as e:
        cflags()
    msg = str(e.value)
    assert msg.startswith("VIBCTL_CFLAGS=") and word in msg and "\n" not in msg, msg


@needs_cc
def test_invalid_value_stops_the_command_with_one_line(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("VIBCTL_CFLAGS", "-O2 -Ofast")
    rc = main(["simulate", "--preset", "csp-f3", "--scenario", "impact", "--controller", "lqr-drive",
               "--duration", "0.01", "--no-plots", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "VIBCTL_CFLAGS" in err, err
