import pytest

from retinject.config import SCHEMA, ConfigError, load_config


def test_defaults_load_and_si_aliases():
    cfg = load_config()
    assert cfg.control.v_max == pytest.approx(0.3e-3)
    assert cfg.scan_geometry().shape == (5, 1024, 1000)


@pytest.mark.parametrize(
    "override, needle",
    [
        ("control.v_max_mm_s=5", "control.v_max_mm_s"),
        ("control.alpha='x'", "expected float"),
        ("control.nope=1", "unknown key control.nope"),
        ("nosuch.key=1", "section"),
        ("can.nodes=[1, 1, 2]", "duplicate"),
        ("control.method='magic'", "not one of"),
        ("daemon.rt=1", "true or false"),
        ("robot.kinematics=[[1.0], [2.0]]", "kinematics"),
    ],
)
def test_bad_values_rejected_with_key_named(override, needle):
    with pytest.raises(ConfigError) as e:
        load_config(overrides=[override])
    assert needle in str(e.value)


def test_every_numeric_key_rejects_out_of_range():
    for sec, keys in SCHEMA.items():
        for k in keys:
            if k.type in (int, float) and k.hi is not None:
                bad = k.hi * 2 + 1
                with pytest.raises(ConfigError, match=f"{sec}.{k.name}"):
                    load_config(overrides={f"{sec}.{k.name}": bad})


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[control\nx=")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    unknown = tmp_path / "u.toml"
    unknown.write_text("[warp]\nspeed = 9\n")
    with pytest.raises(ConfigError, match="unknown section"):
        load_config(unknown)


def test_cli_reports_config_error_without_traceback(capsys):
    from retinject.cli import main

    rc = main(["config", "--set", "control.alpha=0.9"])
    err = capsys.readouterr().err
    assert rc == 2 and "control.alpha" in err and "Traceback" not in err
