"""Config loading: defaults, extends, overrides, and the errors a user can cause."""

from pathlib import Path

import pytest
import yaml

from torchfluid.config import Config, describe, dump_yaml, load_config
from torchfluid.errors import ConfigError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def write(tmp_path, name, data):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_defaults_and_name_from_file(tmp_path):
    cfg = load_config(write(tmp_path, "case.yaml", {"seed": 3}))
    assert cfg.seed == 3
    assert cfg.name == "case"
    assert cfg.sph.rest_density == Config().sph.rest_density


def test_extends_merges_nested_sections(tmp_path):
    write(tmp_path, "base.yaml", {"sph": {"cfl": 0.3, "viscosity": 0.1}, "seed": 1})
    child = write(tmp_path, "child.yaml", {"extends": "base.yaml", "sph": {"cfl": 0.2}})
    cfg = load_config(child)
    assert (cfg.sph.cfl, cfg.sph.viscosity, cfg.seed) == (0.2, 0.1, 1)


def test_an_empty_extends_is_refused_by_name(tmp_path):
    child = write(tmp_path, "child.yaml", {"extends": ""})
    with pytest.raises(ConfigError, match="extends must name one YAML file, got ''"):
        load_config(child)


def test_overrides_parse_yaml_values():
    cfg = load_config(None, ["sph.cfl=0.25", "video.resize=[32, 48]", "fluid.spacing=auto"])
    assert cfg.sph.cfl == 0.25
    assert cfg.video.resize == (32, 48)
    assert cfg.fluid.spacing == "auto"


@pytest.mark.parametrize("overrides, tilt, estimator", [
    (["light=auto", "light.estimator=learned"], "auto", "learned"),
    (["light.estimator=learned", "light=auto"], "auto", "learned"),  # kept: it cannot be auto
    (["light.tilt_deg=30", "light=auto"], "auto", "classical"),  # the later one wins
    (["light=auto", "light.tilt_deg=30"], 30.0, "classical"),
    (["light.estimator=learned", "light=auto", "light=auto"], "auto", "learned"),
])
def test_a_section_set_to_auto_keeps_the_keys_that_cannot_be_auto(overrides, tilt, estimator):
    light = load_config(None, overrides).light
    assert (light.tilt_deg, light.slant_deg, light.estimator) == (tilt, "auto", estimator)


def test_a_section_auto_in_a_base_file_keeps_an_extending_files_keys(tmp_path):
    (tmp_path / "base.yaml").write_text("light: auto\n")
    (tmp_path / "top.yaml").write_text("extends: base.yaml\nlight:\n  estimator: learned\n")
    light = load_config(tmp_path / "top.yaml").light
    assert (light.tilt_deg, light.slant_deg, light.estimator) == ("auto", "auto", "learned")
    (tmp_path / "flip.yaml").write_text("extends: top.yaml\nlight:\n  tilt_deg: 30\n")
    assert load_config(tmp_path / "flip.yaml").light.tilt_deg == 30.0


def test_int_accepted_for_float():
    assert load_config(None, ["sph.gravity=9"]).sph.gravity == 9.0


def test_resolved_yaml_round_trips(tmp_path):
    cfg = load_config(None, ["sph.cfl=0.3", "scene.kind=surge"])
    path = tmp_path / "resolved.yaml"
    path.write_text(dump_yaml(cfg))
    assert load_config(path) == cfg


def test_unknown_key_names_it_and_lists_valid_keys():
    with pytest.raises(ConfigError, match=r"'sph.cfll'.*valid keys at sph: .*cfl"):
        load_config(None, ["sph.cfll=0.3"])


def test_unknown_top_level_key(tmp_path):
    with pytest.raises(ConfigError, match="unknown config key 'bogus'"):
        load_config(write(tmp_path, "bad.yaml", {"bogus": 1}))


@pytest.mark.parametrize(
    "override, pattern",
    [
        ("sph.cfl=fast", r"sph.cfl = 'fast' has the wrong type; expected a number"),
        ("sph.cfl=2.0", r"sph.cfl = 2.0 is out of range: it must be <= 1.0"),
        ("scene.resolution=2", r"scene.resolution = 2 is out of range: it must be >= 8"),
        ("fluid.spacing=fine", r"fluid.spacing = 'fine' has the wrong type"),
        # no stage estimates the tone curve: auto was accepted, then a traceback at the stage
        ("video.camera.gamma=auto", r"expected a number or 'linear' or 'srgb'$"),
        ("device=gpu", r"device = 'gpu' is not accepted; choose one of: auto, cpu, cuda"),
        ("sph.periodic=3", r"expected true or false"),
        ("sph=3", r"sph must be a mapping"),
        ("noequals", r"--set expects key=value"),
        ("scene.seed=-1", r"scene.seed = -1 is out of range: it must be >= 0"),
        ("seed=18446744073709551616", r"seed = 18446744073709551616 is out of range: it must be"),
        ("threads=100000", r"threads = 100000 is out of range: it must be <= 1024"),
    ],
)
def test_bad_values_name_field_value_and_range(override, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_config(None, [override])


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must be a mapping"):
        load_config(listy)


def test_extends_loop_is_an_error(tmp_path):
    write(tmp_path, "a.yaml", {"extends": "b.yaml"})
    write(tmp_path, "b.yaml", {"extends": "a.yaml"})
    with pytest.raises(ConfigError, match="loops back"):
        load_config(tmp_path / "a.yaml")


def test_every_field_has_a_doc():
    rows = describe()
    assert rows and all(doc for _, _, doc in rows), [k for k, _, d in rows if not d]


def test_cli_set_takes_several_overrides_per_flag(capsys):
    from torchfluid.cli import main

    code = main(["config", str(CONFIG_DIR / "gentle_waves.yaml"), "--set", "sph.cfl=0.3", "seed=7",
                 "--set", "guidance.w_a=2"])
    out = capsys.readouterr().out
    assert code == 0
    assert "cfl: 0.3" in out and "seed: 7" in out and "w_a: 2.0" in out


def test_another_root_dataclass_and_choices(tmp_path):
    """load_config builds any config tree (the training config's) with the same checks."""
    from torchfluid.train.config import TrainConfig

    path = tmp_path / "t.yaml"
    path.write_text("optim: {steps: 7}\n")
    cfg = load_config(path, ["data.sizes=[32]"], root=TrainConfig)
    assert isinstance(cfg, TrainConfig) and cfg.name == "t" and cfg.optim.steps == 7
    assert cfg.data.sizes == (32,)
    with pytest.raises(ConfigError, match="unknown config key 'optim.lr_max'"):
        load_config(None, ["optim.lr_max=1"], root=TrainConfig)
    with pytest.raises(ConfigError, match="device = 'tpu' is not accepted; choose one of: auto"):
        load_config(None, ["device=tpu"], root=TrainConfig)
    with pytest.raises(ConfigError, match="heightfield.light_input = 'guess' is not accepted"):
        load_config(None, ["heightfield.light_input=guess"])


def test_scientific_notation_and_text_for_nan_read_as_numbers():
    cfg = load_config(None, ["video.pixel_size=1e-3", "fluid.spacing=5E-2"])
    assert cfg.video.pixel_size == 0.001 and cfg.fluid.spacing == 0.05
    for text in ("nan", "-inf", "Infinity"):
        with pytest.raises(ConfigError, match=f"fluid.spacing = '{text}' is not a finite number"):
            load_config(None, [f"fluid.spacing={text}"])
    with pytest.raises(ConfigError, match="expected a list of integers or null"):
        load_config(None, ["video.resize=5"])


def test_keys_yaml_reads_as_null_or_numbers_are_unknown_keys(tmp_path):
    path = tmp_path / "c.yaml"
    for key in ("null", "3"):
        path.write_text(f"{key}: 3\n")
        with pytest.raises(ConfigError, match="unknown config key '(None|3)'; valid keys at the "
                                              "top level"):
            load_config(path)


def test_numbers_beyond_what_float32_products_hold_are_out_of_range():
    with pytest.raises(ConfigError, match="at most 1e\\+12 in size"):
        load_config(None, ["video.camera.albedo=1e308"])
    assert load_config(None, ["seed=123456789012345"]).seed == 123456789012345  # integers may


def test_auto_over_auto_keeps_the_keys_in_files_as_on_the_command_line(tmp_path):
    (tmp_path / "a.yaml").write_text("light: {estimator: learned}\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\nlight: auto\n")
    (tmp_path / "c.yaml").write_text("extends: b.yaml\nlight: auto\n")
    assert load_config(tmp_path / "c.yaml").light.estimator == "learned"
    assert load_config(tmp_path / "a.yaml", ["light=auto", "light=auto"]).light.estimator == (
        "learned")


def test_lists_nested_too_deeply_are_a_config_error(tmp_path):
    deep = "[" * 5000 + "]" * 5000
    (tmp_path / "deep.yaml").write_text(f"scene: {deep}\n")
    with pytest.raises(ConfigError, match="holds a value YAML cannot read: lists or mappings "
                                          "nested too deeply"):
        load_config(tmp_path / "deep.yaml")
    with pytest.raises(ConfigError, match="the value is not valid YAML"):
        load_config(None, [f"scene.frames={deep}"])
