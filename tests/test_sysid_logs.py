"""Bad input to ``dsd identify``: exit code 2, a message naming file/row/column, no output."""

import pickle

import numpy as np
import pandas as pd
import pytest

from dsd_cli.main import main
from sysid.errors import IdentificationError
from sysid.logs import read_log, unwrap_counter
from sysid.rig import PartialParams, load_rig
from sysid.synth import RIG_TOML, synth_log, true_params


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    df, _ = synth_log(true_params(), seed=5, duration=3.0)
    (d / "rig.toml").write_text(RIG_TOML)
    return d, df


def _run(d, df, capsys, name="bad.csv", text=None, extra=()):
    path = d / name
    if text is not None:
        path.write_text(text)
    else:
        df.to_csv(path, index=False)
    out = d / "out.toml"
    rc = main(
        [
            "identify",
            str(path),
            "--rig",
            str(d / "rig.toml"),
            "-o",
            str(out),
            "--quiet",
            "--report",
            str(d / "rep"),
            *extra,
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2, err
    assert not out.exists() and not (d / "rep").exists()
    assert not list(d.glob(".out.toml*"))  # no temp file left behind
    assert err.startswith("dsd: error: ") and err.count("\n") == 1
    return err


def test_missing_column(good, capsys):
    d, df = good
    err = _run(d, df.drop(columns=["encoder"]), capsys)
    assert "bad.csv" in err and "missing column 'encoder'" in err


@pytest.mark.parametrize(
    "col, row, cell",
    [("voltage", 7, "abc"), ("encoder", 100, "nan"), ("time", 50, ""), ("current", 12, "inf")],
)
def test_non_numeric_nan_empty(good, capsys, col, row, cell):
    d, df = good
    bad = df.astype(object)
    bad.loc[row, col] = cell
    err = _run(d, bad, capsys)
    assert f"row {row + 2}, column '{col}'" in err and "bad.csv" in err


def test_non_integer_counts(good, capsys):
    d, df = good
    bad = df.astype({"encoder": float})
    bad.loc[30, "encoder"] += 0.5
    assert "row 32, column 'encoder': expected integer counts" in _run(d, bad, capsys)


def test_time_not_increasing_duplicated_missing(good, capsys):
    d, df = good
    back = df.copy()
    back.loc[40, "time"] = back.loc[38, "time"]
    assert "row 42, column 'time': time not strictly increasing" in _run(d, back, capsys)
    dup = pd.concat([df.iloc[:200], df.iloc[199:]], ignore_index=True)
    assert "row 202, column 'time': duplicated sample" in _run(d, dup, capsys)
    gap = df.drop(index=range(300, 305)).reset_index(drop=True)
    assert "row 302, column 'time': missing samples" in _run(d, gap, capsys)


def test_too_short_and_not_a_csv(good, capsys):
    d, df = good
    assert "too short" in _run(d, df.iloc[:100], capsys)
    err = _run(d, df, capsys, text="")
    assert "bad.csv" in err and "not a readable CSV" in err


def test_not_exciting_names_the_parameter(good, capsys, tmp_path):
    d, _ = good
    p = true_params()
    still, _ = synth_log(p, seed=1, duration=2.0, bias=0.0, amp=0.0)
    err = _run(d, still, capsys, name="still.csv")
    assert "not exciting enough" in err and "rad/s" in err
    # a forward move that never leaves regime 1: regime 2's parameters are not excited
    t = np.arange(3000) * 1e-3
    slow, _ = synth_log(p, seed=1, duration=3.0, u_cmd=2.0 + 0.5 * np.sin(9 * t))
    err = _run(d, slow, capsys, name="slow.csv")
    assert "not exciting enough" in err and "link.regime2" in err


def test_bad_rig_file(good, capsys):
    d, df = good
    (d / "badrig.toml").write_text(RIG_TOML.replace("[options]", "[options]\nspeed = 3"))
    df.to_csv(d / "ok.csv", index=False)
    rc = main(
        [
            "identify",
            str(d / "ok.csv"),
            "--rig",
            str(d / "badrig.toml"),
            "-o",
            str(d / "o.toml"),
            "--quiet",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "badrig.toml" in err and "options.speed" in err
    assert not (d / "o.toml").exists()


FIXED_LINE = "[fixed]           # nothing fixed: the logs with current give R_M and k_E"


@pytest.mark.parametrize(
    "fixed, expect",
    [
        ("motor.R = 2.3", "[fixed] key 'motor.R' is not an identified parameter"),
        ("geometry.K_G = 3.0", "[fixed] key 'geometry.K_G' is not an identified parameter"),
        ("link.regime1.J = 0.0", "'link.regime1.J' must be > 0 [kg m^2], got 0.0"),
        ("link.regime2.b = -1", "'link.regime2.b' must be >= 0 [N m s/rad], got -1.0"),
        ("motor.R_M = true", "'motor.R_M' must be a number, got True"),
        ('motor.k_E = "0.05"', "'motor.k_E' must be a number"),
    ],
)
def test_bad_fixed_key_or_value_names_file_and_key(good, capsys, fixed, expect):
    """[fixed] is checked against the parameter table (key, unit, admissible range)."""
    d, df = good
    (d / "badfix.toml").write_text(RIG_TOML.replace(FIXED_LINE, f"[fixed]\n{fixed}"))
    df.to_csv(d / "ok.csv", index=False)
    rc = main(
        [
            "identify",
            str(d / "ok.csv"),
            "--rig",
            str(d / "badfix.toml"),
            "-o",
            str(d / "o.toml"),
            "--quiet",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and f"{d / 'badfix.toml'}: " in err and expect in err, err
    assert not (d / "o.toml").exists()


def test_bad_known_value_names_file_and_key(tmp_path):
    (tmp_path / "rig.toml").write_text(
        RIG_TOML.replace("ppr = 2000", "ppr = 0").replace("[geometry]", "[geometry]\nlength = 1")
    )
    with pytest.raises(IdentificationError, match=r"rig.toml: key 'geometry.length' is not"):
        load_rig(tmp_path / "rig.toml")
    (tmp_path / "rig.toml").write_text(RIG_TOML.replace("ppr = 2000", "ppr = 0"))
    with pytest.raises(IdentificationError, match=r"rig.toml: 'encoder.ppr' must be a positive"):
        load_rig(tmp_path / "rig.toml")


def test_rig_values_are_typed_and_picklable(tmp_path):
    """The rig travels to Dask workers (pickle) and keeps its checked values."""
    (tmp_path / "rig.toml").write_text(RIG_TOML.replace(FIXED_LINE, "[fixed]\nmotor.R_M = 2"))
    rig = load_rig(tmp_path / "rig.toml")
    assert isinstance(rig.known, PartialParams) and isinstance(rig.fixed, PartialParams)
    assert dict(rig.fixed) == {"motor.R_M": 2.0} and isinstance(rig.fixed["motor.R_M"], float)
    assert rig.known["encoder.ppr"] == 2000 and rig.counts_per_rev == 8000
    again = pickle.loads(pickle.dumps(rig))
    assert again == rig and again.template() == rig.template()


@pytest.mark.parametrize("bits, signed", [(16, False), (16, True), (32, False)])
def test_counter_rollover_unwrapped(tmp_path, bits, signed):
    rng = np.random.default_rng(bits)
    true = np.cumsum(rng.integers(-900, 2500, 3000))  # up to ~2.5k counts/sample
    span = 1 << bits
    raw = true % span
    if signed:
        raw = (true + span // 2) % span - span // 2
    if bits == 32:
        true = true * 2000 + 3 * span // 2 - 7
        raw = true % span
    c, b, n = unwrap_counter(raw)
    assert b == bits and n > 0
    np.testing.assert_array_equal(c - c[0], true - true[0])
    pd.DataFrame({"time": np.arange(3000) * 1e-3, "voltage": 1.0, "encoder": raw}).to_csv(
        tmp_path / "w.csv", index=False
    )
    log = read_log(tmp_path / "w.csv")
    np.testing.assert_array_equal(log.counts - log.counts[0], true - true[0])
    assert f"{bits}-bit rollover" in log.notes[0] and "w.csv" in log.notes[0]


def test_counter_without_rollover_untouched():
    c, b, n = unwrap_counter(np.array([5, 7, 9, 4000, 8000]))
    assert b is None and n == 0 and c.tolist() == [5, 7, 9, 4000, 8000]


def test_missing_file(good, capsys):
    d, _ = good
    rc = main(
        [
            "identify",
            str(d / "nope.csv"),
            "--rig",
            str(d / "rig.toml"),
            "-o",
            str(d / "o.toml"),
            "--quiet",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "nope.csv: no such log file" in err and not (d / "o.toml").exists()
