"""The encoder zero per log (issue 11, part 3): an incremental encoder starts at an arbitrary
count, and on a crank drive the angle matters.  ``[options] encoder_zero`` is the default,
``[logs."NAME"] encoder_zero`` a log's own, ``"estimate"`` fits it from the data."""

import math
import re

import numpy as np
import pandas as pd
import pytest

from dsd_cli.main import main
from sysid.identification import identify
from sysid.rig import load_rig
from sysid.synth import RIG_TOML, TRUE_VALUES, synth_log, true_params, write_logs

Q = 2 * math.pi / 8000
PERIOD = 2 * math.pi * 66.0
OFFSETS = (-734121, 402317)  # arbitrary start counts


@pytest.fixture(scope="module")
def zeroed(tmp_path_factory):
    d = tmp_path_factory.mktemp("zeroed")
    paths = write_logs(d, true_params(), seeds=(1301, 1302), duration=8.0)
    (d / "rig.toml").write_text(RIG_TOML)
    return d, paths, identify(paths, load_rig(d / "rig.toml"), starts=1)


def _shifted(d, paths):
    out = []
    for pth, off in zip(paths, OFFSETS):
        df = pd.read_csv(pth)
        df["encoder"] += off
        df.to_csv(d / f"s_{pth.name}", index=False)
        out.append(d / f"s_{pth.name}")
    return out


def _rig(d, extra, name="rig2.toml"):
    (d / name).write_text(
        RIG_TOML.replace("input_delay = 1", "input_delay = 1\n" + extra)
        if not extra.startswith("[")
        else RIG_TOML + extra
    )
    return load_rig(d / name)


def test_per_log_zero_in_the_rig_file(zeroed, tmp_path):
    """Each log with its own known zero: the same identification as the zeroed logs."""
    d, paths, a = zeroed
    shifted = _shifted(tmp_path, paths)
    table = "".join(
        f'[logs."{p.name}"]\nencoder_zero = {-off * Q!r}\n' for p, off in zip(shifted, OFFSETS)
    )
    b = identify(shifted, _rig(tmp_path, table), starts=1)
    for ra, rb in zip(a.table, b.table):
        assert rb["estimate"] == pytest.approx(ra["estimate"], rel=1e-6), ra["name"]


def test_estimated_zero_gives_the_accuracy_of_zeroed_logs(zeroed, tmp_path):
    """Arbitrary start counts and encoder_zero = "estimate": every parameter as accurate as
    from the zeroed logs (within the coverage test's bounds, and within two standard errors
    of the zeroed estimates); each zero found, its interval covering."""
    d, paths, a = zeroed
    shifted = _shifted(tmp_path, paths)
    b = identify(shifted, _rig(tmp_path, 'encoder_zero = "estimate"'), starts=1)
    ta, tb = a.to_pandas().set_index("name"), b.to_pandas().set_index("name")
    for k, tv in TRUE_VALUES.items():
        if k.endswith(("J_M", ".J", "k_m", "k_E", "R_M", "M_FR")):
            tol = 0.03 if not k.endswith("M_FR") else 0.05
            assert tb.loc[k, "estimate"] == pytest.approx(tv, rel=tol), k
            assert abs(tb.loc[k, "estimate"] - ta.loc[k, "estimate"]) < 2 * ta.loc[k, "std_error"]
    for p, off in zip(shifted, OFFSETS):
        r = tb.loc[f"encoder_zero[{p.name}]"]
        true = (-off * Q) % PERIOD
        assert r["status"] == "identified" and abs(r["estimate"] - true) < 3 * r["std_error"]
        assert r["std_error"] / 66.0 < math.radians(0.5)  # under half a crank degree
    assert "encoder_zero" in b.timing
    assert set(b.params.identification["encoder_zero"]) == {p.name for p in shifted}


def test_zero_the_data_cannot_pin_down_is_a_warning(zeroed, tmp_path):
    """A log that only moves a crank degree or two in the middle of regime 1 (g flat and
    even there): the zero is 'weak', with a warning on stderr naming another zero that fits
    about as well; the truth lies within what is reported."""
    d, paths, _ = zeroed
    p0 = true_params().with_values({"experiment.phi0": 5.0})
    t = np.arange(6000) * 1e-3
    df, tr = synth_log(p0, 5, duration=6.0, current=False, u_cmd=1.2 * np.sin(2 * np.pi * 3.0 * t))
    assert np.ptp(tr["phi"]) / 66.0 < math.radians(3)
    df["encoder"] += 123457
    df.to_csv(tmp_path / "osc.csv", index=False)
    rig = _rig(tmp_path, '[logs."osc.csv"]\nencoder_zero = "estimate"\n')
    lines = []
    res = identify([paths[0], tmp_path / "osc.csv"], rig, starts=1, progress=lines.append)
    r = res.to_pandas().set_index("name").loc["encoder_zero[osc.csv]"]
    assert r["status"] == "weak" and "cannot pin it down" in r["note"]
    assert any(line.startswith("warning: osc.csv: encoder_zero") for line in lines)
    # the cost is flat there: the truth lies between the interval and the rival the note names
    rival = float(re.search(r"; ([-0-9.e+]+) rad fits about as well", r["note"]).group(1))
    assert min(r["ci95_low"], rival) <= (-123457 * Q) % PERIOD <= max(r["ci95_high"], rival)


def test_held_out_log_with_an_unknown_zero(zeroed, tmp_path):
    """A validation log with an arbitrary start count: its zero is fitted under the
    identified model, and the fit is that of the zeroed validation log."""
    d, paths, a = zeroed
    vdir = tmp_path / "v"
    vdir.mkdir()
    val = write_logs(vdir, true_params(), seeds=(1303,), duration=6.0, currents=(True,))[0]
    shifted = _shifted(tmp_path, [val])[0]
    rig = _rig(tmp_path, f'[logs."{shifted.name}"]\nencoder_zero = "estimate"\n')
    b = identify(paths, rig, starts=1, validate_paths=[shifted, val])
    vs, vz = b.validation
    assert vs.encoder_zero == pytest.approx((-OFFSETS[0] * Q) % PERIOD, abs=0.5)
    assert math.isnan(vz.encoder_zero)
    assert vs.fit_percent_position == pytest.approx(vz.fit_percent_position, abs=0.05)
    assert vs.fit_percent_position > 99.0


def test_fixed_ratio_and_bad_values(tmp_path, capsys):
    from sysid.synth import write_logs as wl

    p = true_params(fixed_ratio_KD=3.0)
    paths = wl(tmp_path, p, seeds=(1311,), duration=6.0, currents=(True,))
    text = (
        RIG_TOML.replace("lam = 1.6922", "K_D = 3.0")
        .replace('phi0 = "extreme"', "phi0 = 0.0")
        .replace("input_delay = 1", 'input_delay = 1\nencoder_zero = "estimate"')
    )
    (tmp_path / "fr.toml").write_text(text)
    res = identify(paths, load_rig(tmp_path / "fr.toml"), starts=1)
    assert any("fixed-ratio drive" in n and "taken as 0" in n for n in res.notes)
    assert not any(r["name"].startswith("encoder_zero[") for r in res.table)
    for bad, where in (
        ('encoder_zero = "guess"', "options.encoder_zero"),
        ('[logs."a.csv"]\nencoder_zero = true', 'logs."a.csv".encoder_zero'),
    ):
        rig = tmp_path / "bad.toml"
        rig.write_text(
            RIG_TOML.replace("input_delay = 1", "input_delay = 1\n" + bad)
            if not bad.startswith("[")
            else RIG_TOML + bad + "\n"
        )
        rc = main(
            [
                "identify",
                str(paths[0]),
                "--rig",
                str(rig),
                "-o",
                str(tmp_path / "o.toml"),
                "--quiet",
            ]
        )
        err = capsys.readouterr().err
        assert rc == 2 and str(rig) in err and where in err and '"estimate"' in err, err
        assert not (tmp_path / "o.toml").exists()
