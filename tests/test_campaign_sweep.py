"""dsd sweep identify: one identification per log on a local Dask cluster, the same numbers
as serially and as ``dsd identify`` on each log alone, near the synthetic rig's truth."""

import pandas as pd
import pytest

from dsd_cli.main import main
from dsd_fmu.params import load_params
from sysid.synth import RIG_TOML, TRUE_VALUES, synth_log, true_params


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep_logs")
    (d / "rig.toml").write_text(RIG_TOML)
    paths = []
    for seed in (21, 22):
        p = d / f"log{seed}.csv"
        synth_log(true_params(), seed=seed, duration=8.0)[0].to_csv(p, index=False)
        paths.append(p)
    return d / "rig.toml", paths


def _sweep(rig, paths, out, *extra):
    return main(
        [
            "sweep",
            "identify",
            *map(str, paths),
            "--rig",
            str(rig),
            "-o",
            str(out),
            "--starts",
            "1",
            "--quiet",
            *extra,
        ]
    )


@pytest.mark.slow  # a local cluster and three identifications
def test_sweep_dask_equals_serial_and_single_identify(tmp_path, logs):
    rig, paths = logs
    assert _sweep(rig, paths, tmp_path / "dask") == 0  # default: local cluster
    assert _sweep(rig, paths, tmp_path / "serial", "--serial") == 0
    a = pd.read_csv(tmp_path / "dask" / "estimates.csv")
    b = pd.read_csv(tmp_path / "serial" / "estimates.csv")
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    assert list(dict.fromkeys(a["log"])) == [str(p) for p in paths]
    # each log identified on its own: the same file as dsd identify on that log alone
    one = tmp_path / "one.toml"
    assert (
        main(
            [
                "identify",
                str(paths[1]),
                "--rig",
                str(rig),
                "-o",
                str(one),
                "--starts",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    swept = load_params(tmp_path / "dask" / "params" / f"{paths[1].stem}.toml")
    alone = load_params(one)
    for key in TRUE_VALUES:
        assert swept.get(key) == alone.get(key), key
    # and near the truth the logs were made from (the identified, well-excited ones)
    w = pd.read_csv(tmp_path / "dask" / "estimates_wide.csv").set_index("log")
    for key in (
        "motor.R_M",
        "motor.k_E",
        "motor.J_M",
        "link.regime1.J",
        "link.regime2.J",
        "link.regime1.M_FR",
        "link.regime2.M_FR",
    ):
        assert (abs(w[key] / TRUE_VALUES[key] - 1) < 0.05).all(), key
    # the two logs are different experiments: different estimates
    assert w["link.regime1.J"].nunique() == 2
    html = (tmp_path / "dask" / "index.html").read_text()
    assert "Spread over the logs" in html and "local Dask cluster" in html
    for p in paths:
        assert f"params/{p.stem}.toml" in html


def test_sweep_bad_log_names_it_and_writes_nothing(tmp_path, logs, capsys):
    rig, paths = logs
    bad = tmp_path / "bad.csv"
    bad.write_text("time,voltage,encoder,current\n0,0,0,0\n0.001,x,1,0\n")
    out = tmp_path / "out"
    assert _sweep(rig, [paths[0], bad], out) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "dsd: error:" in err and "Traceback" not in err
    assert not out.exists()
    assert _sweep(rig, [tmp_path / "missing.csv"], out, "--serial") == 2
    assert "missing.csv: no such log file" in capsys.readouterr().err
    assert not out.exists()
