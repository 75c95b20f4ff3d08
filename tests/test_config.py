"""Config system: every error class gives one ConfigError naming file and key."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from i2ris_torch.config import (
    ConfigError,
    MPPIConfig,
    RunConfig,
    dump_config,
    from_dict,
    load_config,
)

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


def _error(path, overrides=()) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config(path, overrides)
    return info.value


def test_defaults_are_the_paper_presets():
    cfg = load_config(None)
    assert cfg.mppi.num_samples == 20 and cfg.mppi.horizon == 20
    assert cfg.mppi.temperature == 0.01 and cfg.mppi.noise_std == 0.005
    assert (cfg.cost.terminal_weight, cfg.cost.state_weight, cfg.cost.control_weight) == (
        17.0,
        0.2,
        0.6,
    )
    assert cfg.gmr.num_components == 15 and cfg.rbf.num_basis == 10


def test_unknown_key_names_full_key_and_suggestion(tmp_path):
    err = _error(_write(tmp_path, "mppi:\n  num_sample: 3\n"))
    assert err.key == "mppi.num_sample"
    assert "mppi.num_samples" in str(err) and str(tmp_path / "c.yaml") in str(err)


def test_unknown_top_level_section(tmp_path):
    err = _error(_write(tmp_path, "mpi:\n  horizon: 3\n"))
    assert err.key == "mpi" and "'mppi'" in str(err)


@pytest.mark.parametrize(
    "override,key",
    [
        ("mppi.num_samples=0", "mppi.num_samples"),
        ("mppi.horizon=-1", "mppi.horizon"),
        ("mppi.temperature=0", "mppi.temperature"),
        ("mppi.noise_std=-0.1", "mppi.noise_std"),
        ("gmr.num_components=0", "gmr.num_components"),
        ("rbf.num_basis=0", "rbf.num_basis"),
        ("noise.process_coeff=-1", "noise.process_coeff"),
        ("noise.camera_var=-0.1", "noise.camera_var"),
        ("mppi.temperature=.nan", "mppi.temperature"),
        ("mppi.temperature=.inf", "mppi.temperature"),
        ("mppi.temperature=abc", "mppi.temperature"),
        ("mppi.num_samples=2.5", "mppi.num_samples"),
        ("mppi.compile=3", "mppi.compile"),
        ("mppi.sampling=gausian", "mppi.sampling"),
        ("mppi.samples_innermost=true", "mppi.samples_innermost"),
        ("limits.max_increment=0", "limits.max_increment"),
        ("experiment.seeds=[-1]", "experiment.seeds"),
        ("experiment.seeds=[]", "experiment.seeds"),
        ("experiment.seeds=[1, 1]", "experiment.seeds"),
        ("experiment.tuning_seeds=[0]", "experiment.tuning_seeds"),
        ("experiment.seeds=[1.5]", "experiment.seeds[0]"),
        # torch's manual_seed overflows at 2**63: caught by the loader, before any run folder.
        ("experiment.seeds=[9223372036854775808]", "experiment.seeds"),
        ("bench.seed=9223372036854775808", "bench.seed"),
        # scikit-learn's random_state stops at 2**32: refused at load, not at the fit.
        ("gmr.seed=4294967296", "gmr.seed"),
        ("rbf.kmeans_seed=4294967296", "rbf.kmeans_seed"),
        ("experiment.num_points=1000000000000", "experiment.num_points"),
        # Before: the MPC was OOM-killed with no message, the bisection never finished, and
        # the identifier's variance overflowed float32 mid-run with a message naming no key.
        ("mpc.horizon=1000000000", "mpc.horizon"),
        ("mppi.horizon=1001", "mppi.horizon"),
        ("mpc.history_size=100000", "mpc.history_size"),
        ("mppi.temperature_iterations=1000000000", "mppi.temperature_iterations"),
        ("noise.process_coeff=1e30", "noise.process_coeff"),
        ("noise.camera_var=1e30", "noise.camera_var"),
        # An empty name left results.csv's controller column blank; '/' splits TensorBoard tags.
        ("experiment.controllers=[{name: '', type: mppi}]", "experiment.controllers[0].name"),
        ("experiment.controllers=[{name: a/b, type: mppi}]", "experiment.controllers[0].name"),
        ("experiment.repeats=0", "experiment.repeats"),
        ("experiment.references=[]", "experiment.references"),
        ("experiment.controllers=[]", "experiment.controllers"),
        ("experiment.device=GPU 0", "experiment.device"),
        ("experiment.device=cuda:x", "experiment.device"),
        ("name=a/../../b", "name"),
        ("name=..", "name"),
        # Outside float32's range: inf or 0 in a float32 run, which then fails far away.
        ("limits.max_increment=1e300", "limits.max_increment"),
        ("cost.state_weight=1e39", "cost.state_weight"),
        ("mppi.temperature=1e-300", "mppi.temperature"),
        ("experiment.controllers=[{name: M, type: mppi, overrides: {temperature: 1e-300}}]",
         "experiment.controllers[0].overrides.temperature"),
    ],
)
def test_bad_values_name_the_key(override, key):
    err = _error(None, [override])
    assert err.key == key, str(err)
    assert key in str(err)


def test_float_accepts_exponent_without_dot(tmp_path):
    # PyYAML reads 1e-9 (no dot) as a string.
    cfg = load_config(_write(tmp_path, "mppi:\n  temperature: 1e-9\n"))
    assert cfg.mppi.temperature == pytest.approx(1e-9)
    cfg = load_config(None, ["mppi.noise_std=2e-3"])
    assert cfg.mppi.noise_std == pytest.approx(2e-3)


def test_float32_range_applies_to_float32_runs_only():
    cfg = load_config(None, ["limits.max_increment=1e300", "experiment.dtype=float64"])
    assert cfg.limits.max_increment == 1e300
    assert load_config(None, ["mppi.temperature=1e-30"]).mppi.temperature == 1e-30


def test_a_key_that_is_a_list_or_mapping(tmp_path):
    err = _error(_write(tmp_path, "? [a, b]\n: 2\n"))
    assert "a key must be a name, not a list (line 1)" in str(err) and "c.yaml" in str(err)
    err = _error(None, ["mppi={[a]: 1}"])
    assert err.key == "mppi" and "not a list" in str(err)


def test_empty_file(tmp_path):
    err = _error(_write(tmp_path, ""))
    assert "empty" in str(err)


def test_missing_file(tmp_path):
    err = _error(tmp_path / "nope.yaml")
    assert "not found" in str(err) and "nope.yaml" in str(err)


def test_yaml_syntax_error(tmp_path):
    err = _error(_write(tmp_path, "mppi:\n  horizon: [1, 2\n"))
    assert "YAML syntax error" in str(err) and "line" in str(err)


@pytest.mark.parametrize("raw", ["[1", "@x"])
def test_an_override_that_does_not_parse_is_one_line(raw):
    """A YAML error in an override printed YAML's several lines with a caret."""
    err = _error(None, [f"mppi.num_samples={raw}"])
    assert "\n" not in str(err) and err.key == "mppi.num_samples"
    assert "cannot parse value" in str(err)


def test_duplicate_key(tmp_path):
    err = _error(_write(tmp_path, "mppi:\n  horizon: 3\n  horizon: 4\n"))
    assert err.key == "horizon" and "duplicate" in str(err)


def test_top_level_not_mapping(tmp_path):
    err = _error(_write(tmp_path, "- 1\n- 2\n"))
    assert "mapping" in str(err)


def test_section_not_mapping():
    err = _error(None, ["mppi=3"])
    assert err.key == "mppi"


def test_cross_field_check():
    err = _error(None, ["limits.motor_min=4"])
    assert err.key == "limits.motor_min"
    assert "must be < motor_max" in str(err)


def test_removed_keys_point_to_their_new_home():
    # The noise law and the motor range each live in one section now.
    err = _error(None, ["plant.motor_min=-3"])
    assert err.key == "plant.motor_min" and "unknown key" in str(err)
    err = _error(None, ["estimator.noise_law_coef=0.02"])
    assert err.key == "estimator.noise_law_coef"


def test_constructor_and_loader_share_one_walker():
    # The same rule gives the same message from a constructor and from YAML.
    with pytest.raises(ConfigError) as direct:
        MPPIConfig(noise_std=-1.0)
    loaded = _error(None, ["mppi.noise_std=-1.0"])
    assert direct.value.detail == loaded.detail == "must be > 0.0, got -1.0"
    assert direct.value.key == "noise_std" and loaded.key == "mppi.noise_std"


def test_controller_overrides_validated():
    err = _error(
        None,
        ["experiment.controllers=[{name: a, type: mppi, overrides: {num_sampels: 4}}]"],
    )
    assert err.key == "experiment.controllers[0].overrides.num_sampels"
    assert "num_samples" in str(err)


def test_override_syntax():
    err = _error(None, ["mppi.num_samples"])
    assert "key=value" in str(err)


def test_constructor_validates():
    with pytest.raises(ValueError, match="num_samples: must be >= 1, got 0"):
        MPPIConfig(num_samples=0)
    with pytest.raises(ValueError, match="sampling: must be one of"):
        MPPIConfig(sampling="uniform")  # type: ignore[arg-type]


def test_dump_round_trip(tmp_path):
    cfg = load_config(None, ["mppi.num_samples=64", "experiment.repeats=2"])
    p = _write(tmp_path, dump_config(cfg))
    assert load_config(p) == cfg
    assert from_dict({}) == RunConfig()


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_shipped_config_loads(path):
    cfg = load_config(path)
    # A shipped config must round-trip through YAML and name at least one controller.
    assert from_dict(yaml.safe_load(dump_config(cfg))) == cfg
    assert cfg.experiment.controllers and cfg.experiment.seeds


@pytest.mark.parametrize("override, key, message", [
    ("experiment.threads=100000", "experiment.threads", "100000: more than the"),
    ("experiment.timing_threads=100000", "experiment.timing_threads", "100000: more than the"),
    ("noise.process_coeff=0", "noise.process_coeff", "must be > 0 for an evaluation run"),
    ("experiment.references=[star, star]", "experiment.references", "named twice"),
    ("experiment.custom_references={star: [[0, 0], [1, 1]]}", "experiment.references",
     "the name of a built-in reference"),
])
def test_run_checks_name_the_key(override, key, message):
    """What validate_config checks before a run folder is made (the loader cannot: the
    machine's cores, the noise floor that every ratio divides by, reference names)."""
    from i2ris_torch.experiment import validate_config

    cfg = load_config(CONFIGS[0].parent / "smoke.yaml", [override])
    with pytest.raises(ConfigError) as info:
        validate_config(cfg, "smoke.yaml")
    assert info.value.key == key and message in str(info.value), str(info.value)


def test_defaults_are_the_documented_values():
    """Every default docs/method.md states, beside the paper preset above: random-walk
    sampling and 12 bisection steps (§5), the limits (§1), the noise law and load (§2.3), the
    Kalman preset and u_eps (§4), the MPC's solver settings (§6), the estimator (§7), the
    GMR's EM settings (§2.2), the identifier's ridge and k-means restarts (§3), and the
    cost module's own defaults (the paper's weights, used when a controller gets no cost)."""
    from i2ris_torch.control.cost import QuadraticCost

    cfg = load_config(None)
    m = cfg.mppi
    assert m.sampling == "random_walk" and m.temperature_iterations == 12
    assert not m.adaptive_temperature and not m.include_nominal
    lim = cfg.limits
    assert (lim.max_increment, lim.motor_min, lim.motor_max) == (0.2, -3.5, 3.5)
    assert (cfg.noise.process_coeff, cfg.noise.camera_var) == (0.02, 0.01)
    p = cfg.plant
    assert (p.disturbance, p.load_coeff, p.load_frequency, p.load_unit) == (
        "output", 0.03, 10.0, "rad")
    k = cfg.kalman
    assert (k.preset, k.measurement, k.u_eps) == ("default", "increment", 1e-6)
    assert cfg.rbf.init == "pretrained" and cfg.rbf.ridge == 1e-3 and cfg.rbf.kmeans_n_init == 10
    g = cfg.gmr
    assert (g.reg_covar, g.max_iter, g.n_init, g.seed) == (1e-6, 500, 3, 0)
    c = cfg.mpc
    assert (c.optimizer, c.horizon, c.history_size, c.max_step) == ("lbfgs", 20, 10, 0.5)
    assert (c.tolerance_grad, c.tolerance_change, c.max_iterations) == (1e-7, 1e-9, 100)
    assert (c.learning_rate, c.iterations_per_call) == (0.01, 4)
    assert c.per_dof and c.hold_start and c.parallel_line_search
    e = cfg.estimator
    assert (e.innovation_decay, e.process_noise_min) == (0.95, 1e-3)
    q = QuadraticCost()
    assert (q.state_weight.item(), q.control_weight.item(), q.terminal_weight.item()) == (
        0.2, 0.6, 17.0)
