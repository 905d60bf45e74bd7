"""Presets load in one step into typed settings; a wrong key, type or value names the key and
the file (mmcd_model/training/presets.py)."""

from __future__ import annotations

from dataclasses import fields, replace

import pytest
from support import model_fixtures as fx

from mmcd_data.errors import UserError
from mmcd_model.data.augment import Augment
from mmcd_model.nets.auxiliary import AuxWeights
from mmcd_model.training import presets
from mmcd_model.training.config import (
    RESUME_KEYS,
    AMLSettings,
    FitConfig,
    KDSettings,
    TrainSettings,
    fit_record,
)
from mmcd_model.training.presets import fit_config, load_preset


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_committed_presets_load_into_their_dataclasses(name):
    p = load_preset(name)
    assert isinstance(p.kd, KDSettings) and isinstance(p.aml, AMLSettings)
    for train in (p.train, *p.per_case.values()):
        assert isinstance(train, TrainSettings)
        assert isinstance(train.augment, Augment) and isinstance(train.aux, AuxWeights)
    # every table of the preset is a FitConfig field of the same name and dataclass
    cfg = FitConfig(data="d", out="o", train=p.train, kd=p.kd, aml=p.aml, model=dict(p.model))
    assert set(presets.TABLES) <= {f.name for f in fields(FitConfig)}
    assert (cfg.train, cfg.kd, cfg.aml) == (p.train, p.kd, p.aml)


def test_cpu_preset_values_are_typed():
    p = load_preset("cpu")
    assert p.train.augment == Augment(
        color=0.4, grayscale=0.5, shift_px=4, point_jitter_m=0.02, point_dropout=0.1
    )
    assert p.train.aux == AuxWeights(
        cell=1.0, state=1.0, distill=0.0, depth=1.0, lidar_heads="without_ground_truth"
    )
    assert p.train_for("C").epochs == 6 and p.train_for("A").epochs == p.train.epochs
    assert p.train_for("C").val_trials == 0 and p.train_for("C-solo").val_trials == 2
    assert p.kd == KDSettings(3.0, 0.5) and p.aml == AMLSettings(2, 1.0)
    assert p.model["keypoints"] == [128, 32]  # as the file gives it: a list


def write(tmp_path, text: str):
    path = tmp_path / "p.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[trian]\nepochs = 1\n", r"p\.toml: unknown key trian"),
        ("[train]\nepoch = 1\n", r"p\.toml: \[train\] unknown key epoch"),
        ("[train]\nepochs = '8'\n", r"p\.toml: \[train\] epochs must be an integer, not a string"),
        ("[train]\nepochs = true\n", r"\[train\] epochs must be an integer"),
        ("[train]\nlr = 'fast'\n", r"\[train\] lr must be an integer or a number"),
        ("[train]\nval_pin = 3\n", r"\[train\] val_pin must be a string, not an integer"),
        ("[train]\nbrake_weight = true\n", r"brake_weight must be an integer or a number or a"),
        ("[train]\nepochs = 0\n", r"p\.toml: bad \[train\] table \(epochs, batch size"),
        ('[train]\nfamily = "x"\n', r"p\.toml: bad \[train\] table \(family must be one of"),
        ("[train.per_case.C]\nchunks = 0\n", r"p\.toml: bad \[train.per_case.C\] table"),
        ("[train]\naugment = { colour = 0.4 }\n", r"\[train.augment\] unknown key colour"),
        ("[train]\naux = { cell = -1.0 }\n", r"p\.toml: bad \[train.aux\] table"),
        ("[train.per_case.E]\nepochs = 2\n", r"\[train.per_case\] unknown case folders E"),
        ("[train.per_case.C]\nepoch = 2\n", r"\[train.per_case.C\] unknown key epoch"),
        ("[kd]\ntemp = 3.0\n", r"\[kd\] unknown key temp"),
        ("[kd]\nalpha = 2.0\n", r"p\.toml: bad \[kd\] table"),
        ('[kd]\nsoft_on = "some"\n', r"p\.toml: bad \[kd\] table"),
        ("[aml]\nrounds = 0\n", r"p\.toml: bad \[aml\] table"),
        ("[model]\nuse_lidar = false\n", r"\[model\] unknown key use_lidar"),
        ("[model]\nkeypoints = 128\n", r"\[model\] keypoints must be an array"),
        ("[model]\nkeypoints = [32, 128]\n", r"p\.toml: bad \[model\] table .*decreasing"),
        ("[model]\nimage_size = 96.5\n", r"\[model\] image_size must be an integer"),
        ("train = 3\n", r"p\.toml: \[train\] must be a table"),
    ],
)
def test_a_wrong_setting_names_the_key_and_the_file(tmp_path, text, message):
    with pytest.raises(UserError, match=message):
        load_preset(write(tmp_path, text))


def test_integers_are_accepted_where_a_number_is_expected(tmp_path):
    p = load_preset(write(tmp_path, "[train]\nlr = 1\nwarmup = 0\n[kd]\ntemperature = 2\n"))
    assert p.train.lr == 1 and p.kd.temperature == 2


def test_fit_config_turns_tables_into_dataclasses_and_refuses_bad_ones():
    cfg = FitConfig(
        data="d",
        out="o",
        train={"augment": {"color": 0.2}, "aux": {"cell": 1.0}},
        kd={"alpha": 0.25},
        aml={"rounds": 3},
    )
    assert cfg.train.augment == Augment(color=0.2) and cfg.train.aux == AuxWeights(cell=1.0)
    assert cfg.kd == KDSettings(alpha=0.25) and cfg.aml == AMLSettings(rounds=3)
    with pytest.raises(UserError, match="bad augment table"):
        FitConfig(data="d", out="o", train={"augment": {"colour": 0.2}})
    with pytest.raises(UserError, match="kd must be a KDSettings or a table"):
        FitConfig(data="d", out="o", kd=0.5)


def test_the_saved_record_and_the_resume_keys_follow_the_fields():
    """config.json's "fit" is the tree in the flat layout runs have always saved: [train] at the
    top, [kd] prefixed kd_, the other tables by name; --resume compares every setting but those
    marked ANY_ON_RESUME."""
    cfg = FitConfig(data="d", out="o", kd={"alpha": 0.25}, train={"aux": {"cell": 1.0}})
    record = fit_record(cfg)
    assert record["kd_alpha"] == 0.25 and record["aux"]["cell"] == 1.0 and "kd" not in record
    assert record["aml"] == {"rounds": 2, "match_weight": 1.0} and "train" not in record
    train_keys = {f.name for f in fields(TrainSettings)}
    kd_keys = {f"kd_{f.name}" for f in fields(KDSettings)}
    own = {f.name for f in fields(FitConfig)} - {"train", "kd", "preset_set"}
    assert set(record) == train_keys | kd_keys | own  # preset_set only when given
    assert set(RESUME_KEYS) == set(record) - {
        *("out", "preset", "resume", "device", "cache", "aml", "epochs", "workers"),
    }


def test_settings_over_a_preset_are_typed_as_the_file_is():
    """`fit --set KEY=VALUE`: one setting without copying the preset file."""
    base = load_preset("cpu")
    p = load_preset(
        "cpu",
        [
            "aux.cell=0",  # a [train] key needs no `train.`
            "train.aux.state=0.5",
            "kd.alpha=0.25",
            "model.image_size=128",
            "train.per_case.C.epochs=3",
            "lr_schedule=constant",  # a bare word is a string
            'train.brake_weight="balanced"',
        ],
    )
    assert p.train.aux == replace(base.train.aux, cell=0.0, state=0.5)
    assert p.kd.alpha == 0.25 and p.kd.temperature == base.kd.temperature
    assert p.model["image_size"] == 128 and p.model["keypoints"] == base.model["keypoints"]
    assert p.train_for("C").epochs == 3 and p.train_for("A").epochs == 8
    assert p.train_for("C").aux == p.train.aux  # [train]'s settings under the per-case ones
    assert p.train.lr_schedule == "constant" and p.train.brake_weight == "balanced"
    assert p.path == base.path  # the file it came from; the settings are the caller's to record
    assert load_preset("cpu") == base  # the file itself is untouched


@pytest.mark.parametrize(
    "setting, message",
    [
        ("aux.cel=0", r"--set aux.cel=0: \[train.aux\] unknown key cel"),
        ("kd.alpha=2", r"--set kd.alpha=2: bad \[kd\] table"),
        ("epochs=many", r"--set epochs=many: \[train\] epochs must be an integer, not a string"),
        ("model.use_lidar=true", r"\[model\] unknown key use_lidar"),  # the case decides it
        ("epochs.x=1", r"--set epochs.x=1: train.epochs is a setting, not a table"),
        ("nonsense", r"--set nonsense: expected KEY=VALUE"),
        ("optimizer=sgd", r"--set optimizer=sgd: unknown key optimizer"),
    ],
)
def test_a_wrong_setting_over_a_preset_names_it(setting, message):
    with pytest.raises(UserError, match=message):
        load_preset("cpu", [setting])


def test_a_fit_config_records_its_settings_and_uses_their_values(tmp_path):
    case = fx.write_case(tmp_path, "A")
    cfg = presets_fit_config(case, ["aux.cell=0", "train.epochs=2", "kd.alpha=0.25"])
    assert cfg.train.aux.cell == 0.0 and cfg.train.epochs == 2 and cfg.kd.alpha == 0.25
    assert cfg.preset_set == ("aux.cell=0", "train.epochs=2", "kd.alpha=0.25")
    assert "preset_set" in fit_record(cfg) and fit_record(cfg)["kd_alpha"] == 0.25
    plain = presets_fit_config(case, [])
    assert plain.train.aux.cell == 1.0 and "preset_set" not in fit_record(plain)
    # the command line's own options still win over the preset and its settings, each reaching
    # the field of its name
    given = presets_fit_config(case, ["train.epochs=2"], epochs=5, lr=0.5, seed=7)
    assert (given.train.epochs, given.train.lr, given.seed) == (5, 0.5, 7)
    with pytest.raises(TypeError, match="unexpected settings alpha"):
        presets_fit_config(case, [], alpha=0.1)


def presets_fit_config(case, settings, **kw):
    return fit_config(str(case), "unused", "cpu", preset_set=tuple(settings), **kw)
