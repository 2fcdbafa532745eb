import dataclasses
import json
import os

import jax
import pytest

from jax_assembly import presets
from jax_assembly.config import (MODEL_SECTIONS, REMOVED, REMOVED_AT, Config, ModelConfig, from_dict, load_config_file,
                                 migrate_config, override, to_dict)
from jax_assembly.presets import default_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_configs_are_hashable_and_round_trip():
    for name in presets.NAMES:
        c = presets.get(name)
        hash(c)
        assert from_dict(to_dict(c)) == c


def test_override_types_and_errors():
    c = default_config()
    c2 = override(c, ["model.k=10", "model.rot_head=vn", "train.lr=3e-4", "model.te=false",
                      "model.regressor_widths=(64,32)", "train.steps=5"])
    assert (c2.model.k, c2.model.rot_head, c2.train.lr, c2.model.te) == (10, "vn", 3e-4, False)
    assert c2.model.regressor_widths == (64, 32) and c2.train.steps == 5
    assert override(c, ["train.lr=1"]).train.lr == 1.0  # int accepted for float
    with pytest.raises(KeyError, match="unknown config key 'model.kk'.*model.k"):
        override(c, ["model.kk=3"])
    with pytest.raises(ValueError, match="bad value for model.k"):
        override(c, ["model.k=abc"])
    with pytest.raises(ValueError, match="key=value"):
        override(c, ["model.k"])


def test_model_settings_are_sectioned_by_stage():
    """Every model field is in exactly one stage's section, the sections in declaration order."""
    fields = [f.name for f in dataclasses.fields(ModelConfig)]
    assert [name for section in MODEL_SECTIONS.values() for name in section] == fields
    assert list(MODEL_SECTIONS) == ["encoder", "pose_head", "contact_head", "solve", "object", "training"]


def _old_stored_config(**model):
    """A config as a checkpoint of commit c93e1e6 stored it: the removed options at their defaults
    (and ``model`` changes), the loss weights of their heads."""
    d = to_dict(presets.get("mating_contact"))
    d["model"].update({k.split(".")[1]: list(v) if isinstance(v, tuple) else v for k, v in REMOVED.items()})
    d["model"].update({"part_context_heads": 4, **model})
    d["loss"].update(branch=0.5, pair_contact=0.0)
    return json.loads(json.dumps(d))


def test_migrate_config_drops_the_removed_options_where_they_were_off():
    old = _old_stored_config()
    new = migrate_config(old)
    assert new == to_dict(presets.get("mating_contact"))
    assert "part_context" in old["model"]                                  # the input is left as it was
    assert from_dict(old) == presets.get("mating_contact")
    # a setting that acted only through a removed option is dropped at any value
    assert from_dict(_old_stored_config(part_context_heads=2)) == presets.get("mating_contact")


@pytest.mark.parametrize("change", [dict(part_context=64), dict(fa_branches="hypotheses"), dict(fa_mlp=[256, 256]),
                                    dict(pool="attention"), dict(trans_context=4)])
def test_migrate_config_refuses_a_removed_option_that_was_on(change):
    key = next(iter(change))
    with pytest.raises(ValueError, match=f"model.{key}=.*{REMOVED_AT}"):
        from_dict(_old_stored_config(**change))
    with pytest.raises(KeyError, match=f"model.{key}.*{REMOVED_AT}"):
        override(default_config(), [f"model.{key}=1"])


def test_shipped_configs_migrate_to_their_stored_values():
    """The shipped checkpoints' stored configs (written before the options were removed): every
    removed option they hold was off, and every other stored setting loads at its stored value."""
    from jax_assembly.pretrained import available, pretrained_path
    for name in available():
        with open(os.path.join(pretrained_path(name), "config", "metadata")) as f:
            stored = json.load(f)
        migrated, loaded = migrate_config(stored), to_dict(from_dict(stored))
        for section in ("model", "loss"):
            assert not {f"{section}.{k}" for k in migrated[section]} & set(REMOVED), name
            assert migrated[section] == {k: loaded[section][k] for k in migrated[section]}, (name, section)


def test_config_files_load_and_match_presets():
    names = [f[:-3] for f in os.listdir(os.path.join(ROOT, "configs")) if f.endswith(".py")]
    assert {"default", "mating", "fracture", "fracture20", "smoke", "no_corr", "no_te", "no_adv", "baseline", "probe",
            "mating_paper", "fracture_paper"} <= set(names)
    for n in names:
        c = load_config_file(os.path.join(ROOT, "configs", f"{n}.py"))
        assert isinstance(c, Config)
    frac = load_config_file(os.path.join(ROOT, "configs", "no_corr.py:fracture_paper"))
    assert frac.model.corr is False and frac.data.max_parts == 8 and frac.name == "fracture_paper_no_corr"
    base = load_config_file(os.path.join(ROOT, "configs", "baseline.py"))  # the recipe without its frames
    assert (base.model.encoder, base.model.frame) == ("fa", "none")
    assert load_config_file(os.path.join(ROOT, "configs", "baseline.py:mating_paper")).model.encoder == "dgcnn"
    assert load_config_file(os.path.join(ROOT, "configs", "mating_paper.py")).model == presets.PAPER_MODEL
    assert presets.get("mating_paper_no_te").model.te is False
    with pytest.raises(ValueError, match="changes nothing"):
        presets.get("mating_no_te")  # the recipe has no translation embedding to remove
    with pytest.raises(ValueError, match="changes nothing"):
        presets.get("fracture_no_corr")  # nor a part correlation
    with pytest.raises(FileNotFoundError):
        load_config_file("configs/nope.py")


def test_default_config_is_static_for_jit():
    c = default_config()
    f = jax.jit(lambda x, config: x * config.model.k, static_argnames="config")
    assert int(f(1, config=c)) == c.model.k


def test_ablation_defaults_follow_one_rule():
    # the recipe keeps its equivariance, so `baseline` ablates it; it has no correlation,
    # translation embedding or adversarial loss, so those three ablate the paper's architecture
    assert presets.ablation_base("baseline") == "mating"
    for which in ("no_corr", "no_te", "no_adv"):
        assert presets.ablation_base(which) == "mating_paper"
        flag = {"no_corr": "corr", "no_te": "te", "no_adv": "adv"}[which]
        assert getattr(presets.RECIPE_MODEL, flag) is False and getattr(presets.PAPER_MODEL, flag) is True
    for which in presets.ABLATIONS:
        c = load_config_file(os.path.join(ROOT, "configs", f"{which}.py"))
        assert c == presets.ablation(None, which) == presets.from_spec(which)
        assert c.name == f"{presets.ablation_base(which)}_{which}"
    with pytest.raises(ValueError, match="unknown ablation"):
        presets.ablation_base("no_such")


def test_preset_names_match_the_config_files():
    for f in os.listdir(os.path.join(ROOT, "configs")):
        if f.endswith(".py"):
            assert load_config_file(os.path.join(ROOT, "configs", f)) == presets.from_spec(f[:-3]), f
    assert presets.from_spec("no_te:fracture_paper") == load_config_file(
        os.path.join(ROOT, "configs", "no_te.py:fracture_paper"))
    assert presets.from_spec("mating_paper_no_adv").model.adv is False
    with pytest.raises(KeyError, match="unknown preset 'nope'"):
        presets.from_spec("nope")
    with pytest.raises(KeyError, match="only an ablation"):
        presets.from_spec("mating:fracture")
    with pytest.raises(ValueError, match="changes nothing"):
        presets.from_spec("no_corr:mating")


def test_every_preset_states_its_runtime_and_result():
    for fn in (presets.default, presets.mating, presets.fracture, presets.fracture20, presets.mating_paper,
               presets.fracture_paper, presets.smoke, presets.probe, presets.ablation):
        assert "Expected:" in fn.__doc__, fn.__name__


def test_config_by_name_from_any_directory(tmp_path, monkeypatch):
    from jax_assembly.cli import is_preset_name, resolve_config
    monkeypatch.chdir(tmp_path)  # no configs/ folder here
    assert resolve_config("mating", []) == presets.get("mating")
    c = resolve_config("no_te:fracture_paper", ["train.steps=7"], seed=3)
    assert (c.name, c.train.steps, c.train.seed, c.model.te) == ("fracture_paper_no_te", 7, 3, False)
    assert is_preset_name("mating") and is_preset_name("no_corr:fracture_paper")
    assert not is_preset_name("configs/mating.py") and not is_preset_name("my.py:arg")
    (tmp_path / "mine.py").write_text("from jax_assembly import presets\n\n\ndef get_config():\n"
                                      "    return presets.get('smoke')\n")
    assert resolve_config("mine.py", []) == presets.get("smoke")  # a file still works
    with pytest.raises(FileNotFoundError):
        resolve_config("nope.py", [])
