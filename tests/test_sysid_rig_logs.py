"""Logs as rigs write them (issue 11, part 4): their own column names, a normalised voltage,
``;`` and decimal commas, jittered time stamps, a time column in ms, the part of a log to
use; every bad option named with its file and key, exit code 2, nothing written."""

import numpy as np
import pandas as pd
import pytest

from dsd_cli.main import main
from dsd_fmu.simulate import encoder_counts
from sysid.identification import identify
from sysid.output_error import simulate_states_var
from sysid.rig import load_rig
from sysid.synth import RIG_TOML, TRUE_VALUES, excitation, synth_log, true_params

MAPPED = """
[columns]
time = "time_s"
voltage = "u_norm"
encoder = "enc_counts"
current = "i_A"
"""


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("rl")
    p = true_params()
    dfs = [
        synth_log(p, seed, duration=6.0, current=cur)[0] for seed, cur in ((81, True), (82, False))
    ]
    return d, p, dfs


def _rig(d, extra="", name="rig.toml", base=RIG_TOML):
    text = base.replace("[options]", "[options]\n" + extra.split("##")[0]) if extra else base
    if "##" in extra:
        text += extra.split("##")[1]
    (d / name).write_text(text)
    return d / name


def _rig_style(df, supply=12.0):
    """A log as a rig's DAQ writes it: its own names, the command in [-1, 1]."""
    out = pd.DataFrame(
        {"time_s": df.time, "u_norm": df.voltage / supply, "enc_counts": df.encoder, "tach": 0.0}
    )
    if "current" in df:
        out["i_A"] = df.current
    return out


def test_columns_voltage_scale_and_semicolon_decimal_comma(logs, tmp_path):
    """The same logs written with the rig's names, a normalised command, ';' and decimal
    commas identify to the same values as the plain ones; notes say how they were read."""
    d, p, dfs = logs
    plain = []
    for k, df in enumerate(dfs):
        df.to_csv(tmp_path / f"plain{k}.csv", index=False, float_format="%.10g")
        plain.append(tmp_path / f"plain{k}.csv")
    styled = []
    for k, df in enumerate(dfs):
        text = _rig_style(df).to_csv(index=False, sep=";", float_format="%.10g", decimal=",")
        (tmp_path / f"daq{k}.csv").write_text(text)
        styled.append(tmp_path / f"daq{k}.csv")
    a = identify(plain, load_rig(_rig(tmp_path, name="plain.toml")), starts=1)
    rig = load_rig(_rig(tmp_path, "voltage_scale = 12.0\n##" + MAPPED, name="daq.toml"))
    b = identify(styled, rig, starts=1)
    for ra, rb in zip(a.table, b.table):
        assert rb["estimate"] == pytest.approx(ra["estimate"], rel=1e-6), ra["name"]
    assert any("read as ';'-separated with decimal commas" in n for n in b.notes)


def _real_jitter_log(p, seed, dur=6.0, jit=2e-4, current=True):
    """Sampled at jittered instants, stamped exactly (the plant integrated on the stamps)."""
    rng = np.random.default_rng(seed)
    n = int(dur * 1000)
    t = np.arange(n) * 1e-3 + rng.uniform(-jit, jit, n)
    t[0] = 0.0
    u_cmd = excitation(np.arange(n) * 1e-3, rng)
    u_app = np.concatenate([[u_cmd[0]], u_cmd[:-1]])
    phi, om = simulate_states_var(p.vector(), p.phi0, 0.0, u_app[:-1].copy(), np.diff(t), 8)
    df = pd.DataFrame(
        {
            "time": t,
            "voltage": u_cmd + 0.02 * rng.standard_normal(n),
            "encoder": encoder_counts(phi, 8000),
        }
    )
    if current:
        df["current"] = (u_app - p.motor.k_E * om) / p.motor.R_M + 0.01 * rng.standard_normal(n)
    return df


@pytest.mark.parametrize("kind", ["noisy stamps", "sampled at the stamps"])
def test_jittered_time_stamps(logs, tmp_path, kind):
    """+-0.2 ms of jitter at 1 kHz: the stamps are a noisy record of uniform sampling, or the
    true (jittered) sampling instants; the encoder tells which, the note says it, and the
    accuracy is that of a clean log (the coverage test's bounds)."""
    d, p, dfs = logs
    rng = np.random.default_rng(7)
    paths = []
    for k, df in enumerate(dfs):
        if kind == "noisy stamps":
            df = df.copy()
            df["time"] = df["time"] + rng.uniform(-2e-4, 2e-4, len(df))
        else:
            df = _real_jitter_log(p, 90 + k, current=k == 0)
        df.to_csv(tmp_path / f"j{k}.csv", index=False, float_format="%.9g")
        paths.append(tmp_path / f"j{k}.csv")
    res = identify(paths, load_rig(_rig(tmp_path)), starts=1)
    word = "uniform sampling" if kind == "noisy stamps" else "the logged stamps"
    assert sum(word in n and "jitter" in n for n in res.notes) == 2, res.notes
    t = res.to_pandas().set_index("name")
    for k in ("motor.J_M", "link.regime1.J", "link.regime2.J", "motor.R_M", "motor.k_E"):
        assert t.loc[k, "estimate"] == pytest.approx(TRUE_VALUES[k], rel=0.03), k
    for k in ("link.regime1.M_FR", "link.regime2.M_FR"):
        assert t.loc[k, "estimate"] == pytest.approx(TRUE_VALUES[k], rel=0.05), k


def test_from_until_uses_part_of_a_log(logs, tmp_path):
    """A log whose tail is wrong (the voltage column after a power cut, then garbage
    cells): until = ... cuts it; a bad cell inside the part is reported on its file line."""
    d, p, dfs = logs
    df = dfs[0].copy()
    df.loc[df.time > 5.0, "voltage"] = 9.6  # the logged command after the cut
    df = df.astype({"voltage": object})
    df.loc[df.time > 5.5, "voltage"] = "n/a"
    df.to_csv(tmp_path / "cut.csv", index=False)
    dfs[1].to_csv(tmp_path / "other.csv", index=False)
    table = '##\n[logs."cut.csv"]\nuntil = 4.99\n[logs."nothere.csv"]\nfrom = 1.0\n'
    rig = load_rig(_rig(tmp_path, table))
    res = identify([tmp_path / "cut.csv", tmp_path / "other.csv"], rig, starts=1)
    assert len(res.logs[0]) == 4991 and res.logs[0].t[-1] == pytest.approx(4.99)  # ends in
    assert any('[logs."nothere.csv"] names no file beside the logs' in n for n in res.notes)
    t = res.to_pandas().set_index("name")
    assert t.loc["link.regime1.J", "estimate"] == pytest.approx(0.12, rel=0.05)
    # from inside the garbage: the first bad cell of the part is named on its file line
    rig = load_rig(_rig(tmp_path, '##\n[logs."cut.csv"]\nfrom = 1.0\n', name="r2.toml"))
    with pytest.raises(Exception, match=r"cut.csv: row 5503, column 'voltage'"):
        identify([tmp_path / "cut.csv"], rig, starts=1)


def _fails(tmp_path, capsys, rig_text, logs_, *match):
    (tmp_path / "bad.toml").write_text(rig_text)
    out = tmp_path / "out.toml"
    rc = main(
        [
            "identify",
            *map(str, logs_),
            "--rig",
            str(tmp_path / "bad.toml"),
            "-o",
            str(out),
            "--quiet",
            "--report",
            str(tmp_path / "rep"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2, err
    assert not out.exists() and not (tmp_path / "rep").exists()
    assert err.startswith("dsd: error: ") and err.count("\n") == 1
    for m in match:
        assert m in err, err
    return err


def test_bad_new_options(logs, tmp_path, capsys):
    d, p, dfs = logs
    log = tmp_path / "ok.csv"
    dfs[0].to_csv(log, index=False)
    rig = str(tmp_path / "bad.toml")
    _fails(
        tmp_path,
        capsys,
        RIG_TOML + '[columns]\nspeed = "w"\n',
        [log],
        rig,
        "unknown key 'columns.speed'",
    )
    _fails(
        tmp_path,
        capsys,
        RIG_TOML + '[columns]\nvoltage = "u_norm"\n',
        [log],
        str(log),
        "missing column 'u_norm'",
        '[columns] voltage = "u_norm"',
    )
    _fails(
        tmp_path,
        capsys,
        RIG_TOML + '[columns]\nvoltage = "v"\ncurrent = "v"\n',
        [log],
        rig,
        "maps voltage and current to the same column 'v'",
    )
    _fails(
        tmp_path,
        capsys,
        RIG_TOML + '[logs."ok.csv"]\nfrom = 3.0\nuntil = 2.0\n',
        [log],
        rig,
        '[logs."ok.csv"] until = 2.0 s is not after from = 3.0 s',
    )
    _fails(
        tmp_path,
        capsys,
        RIG_TOML + '[logs."ok.csv"]\nfrom = 30.0\n',
        [log],
        str(log),
        "from = 30 s is after the log's last sample",
    )
    _fails(
        tmp_path,
        capsys,
        RIG_TOML + '[logs."ok.csv"]\nuntil = "end"\n',
        [log],
        rig,
        '[logs."ok.csv"] until must be a time in s',
    )
    _fails(
        tmp_path,
        capsys,
        RIG_TOML + '[logs."ok.csv"]\nstart = 1.0\n',
        [log],
        rig,
        "unknown key 'start' in [logs.\"ok.csv\"]",
    )
    _fails(
        tmp_path,
        capsys,
        RIG_TOML + '[logs."ok.csv"]\nfrom = 5.7\n',
        [log],
        str(log),
        "too short to identify",
        "between from and until",
    )
    _fails(
        tmp_path,
        capsys,
        RIG_TOML.replace("[options]", "[options]\nvoltage_scale = 0"),
        [log],
        rig,
        "'options.voltage_scale' must be a non-zero number",
    )


def test_time_in_ms_and_dialects(logs, tmp_path, capsys):
    d, p, dfs = logs
    ms = dfs[0].assign(time=dfs[0].time * 1000)
    ms.to_csv(tmp_path / "ms.csv", index=False)
    _fails(
        tmp_path,
        capsys,
        RIG_TOML,
        [tmp_path / "ms.csv"],
        "ms.csv: column 'time'",
        "looks like milliseconds",
    )
    slow = dfs[0].assign(time=dfs[0].time * 2)
    slow.to_csv(tmp_path / "slow.csv", index=False)
    _fails(
        tmp_path,
        capsys,
        RIG_TOML,
        [tmp_path / "slow.csv"],
        "slow.csv",
        "500 Hz",
        "experiment.sample_rate is 1000 Hz",
    )
    text = dfs[0].to_csv(index=False, decimal=",", float_format="%.6g")
    (tmp_path / "quoted.csv").write_text(text)  # pandas quotes "0,001"
    _fails(
        tmp_path,
        capsys,
        RIG_TOML,
        [tmp_path / "quoted.csv"],
        "quoted.csv: row 3",
        "got '0,001' (a decimal comma in a comma-separated file",
    )
    (tmp_path / "comma.csv").write_text(text.replace('"', ""))
    _fails(
        tmp_path,
        capsys,
        RIG_TOML,
        [tmp_path / "comma.csv"],
        "comma.csv: row 2",
        "decimal commas in a comma-separated file cannot be read",
    )
    # tab-separated with decimal commas is read
    (tmp_path / "tab.csv").write_text(
        dfs[0].to_csv(index=False, sep="\t", decimal=",", float_format="%.10g")
    )
    from sysid.logs import read_log

    lg = read_log(tmp_path / "tab.csv")
    np.testing.assert_allclose(lg.voltage, dfs[0].voltage, rtol=1e-9)
    assert lg.notes == ["tab.csv: read as tab-separated with decimal commas"]


def test_all_zero_voltage_names_the_file(logs, tmp_path, capsys):
    d, p, dfs = logs
    z = dfs[0].assign(voltage=0.0, encoder=int(dfs[0].encoder.iloc[0]))
    z.to_csv(tmp_path / "zero.csv", index=False)
    _fails(tmp_path, capsys, RIG_TOML, [tmp_path / "zero.csv"], "zero.csv: ")
