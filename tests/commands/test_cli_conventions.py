"""The conventions of docs/cli.md, checked on both typer apps by introspection: every command goes
through cli/command.py; `--workers` means processes (generate, ingest) and the loader's are
`--loader-workers`; every default `--help` shows is a value, read from the config dataclass
(cli/defaults.py) and equal to its default; every long command takes `--progress/--no-progress`
and its bars obey it; ingest lists the formats discovery knows; `--help` loads no heavy
library."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys

import pytest
import typer
from support.split_fixtures import build_dataset
from typer.testing import CliRunner

from cli import defaults
from cli.command import PROGRESS, progress_option
from cli.data import app as data_app
from cli.errors import USAGE
from cli.model import app as model_app
from mmcd_data.io import progress
from mmcd_data.sources.options import FORMATS

APPS = {"mmcd-data": data_app, "mmcd-model": model_app}
LONG = {
    *("generate", "ingest", "split", "probe", "verify"),
    *("fit", "eval", "reproduce", "stress", "drive"),
}
SHORT = {"show", "info"}  # a table or one picture: nothing to follow
WIDE = {"COLUMNS": "250"}  # rich wraps help to the terminal; wide, a phrase stays on one line


def commands():
    for prog, app in APPS.items():
        for cmd in app.registered_commands:
            yield prog, app, cmd


def options(cmd) -> dict[str, object]:
    """parameter name → typer ParameterInfo of one command."""
    fn = inspect.unwrap(cmd.callback)
    return {name: p.default for name, p in inspect.signature(fn).parameters.items()}


def flags(cmd) -> set[str]:
    out = set()
    for name, info in options(cmd).items():
        decls = getattr(info, "param_decls", None) or ()
        out |= {d for decl in decls for d in decl.split("/")} or {"--" + name.replace("_", "-")}
    return out


def help_text(app, name: str) -> str:
    res = CliRunner().invoke(app, [name, "--help"], env=WIDE)
    assert res.exit_code == 0, res.output
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", res.output).split())  # the words, without the boxes


def test_every_command_joins_through_register():
    for prog, _, cmd in commands():
        assert getattr(cmd.callback, "registered", False), f"{prog} {cmd.name}"


def test_workers_are_processes_and_the_loaders_are_loader_workers():
    with_workers = {cmd.name for _, _, cmd in commands() if "--workers" in flags(cmd)}
    with_loader = {cmd.name for _, _, cmd in commands() if "--loader-workers" in flags(cmd)}
    assert with_workers == {"generate", "ingest", "drive"}  # drive: episodes in processes
    assert with_loader == {"fit", "eval", "reproduce"}


@pytest.mark.parametrize("command", ["fit", "eval", "reproduce"])
def test_workers_on_a_model_command_is_an_error_naming_loader_workers(command):
    res = CliRunner().invoke(model_app, [command, "--workers", "2"], env=WIDE)
    assert res.exit_code == USAGE and "No such option: --workers" in res.output
    assert "--loader-workers" in res.output  # click's own suggestion, no alias to keep


def test_every_default_in_help_is_a_value():
    for _, app, cmd in commands():
        text = help_text(app, cmd.name)
        assert not re.search(r"[A-Z]\w*Config(?:'s|\.)|LidarSpec|CameraSpec", text), cmd.name
        assert "(default" not in text, f"{cmd.name}: a default in prose, not in [default: …]"


def test_each_default_shown_is_the_dataclass_default():
    """cli/defaults.py reads them from the modules' sources; here the modules are imported."""
    assert len(defaults.DECLARED) >= 40  # every command's, filled when cli.data / cli.model load
    modules = {module for module, _ in defaults.DECLARED}
    assert {
        "mmcd_data.sim.generate",
        "mmcd_data.probe.learnability",
        "mmcd_data.split.trials",
        "mmcd_model.training.config",
        "mmcd_model.evaluation.evaluate",
        "mmcd_model.evaluation.reproduce",
        "mmcd_model.evaluation.stress",
        "mmcd_model.evaluation.drive",
    } <= modules
    for (module, path), value in defaults.DECLARED.items():
        assert defaults.actual(module, path) == value, f"{module}.{path}"


def test_help_shows_the_model_defaults_it_used_to_write_twice():
    assert "[default: 16]" in help_text(model_app, "eval")  # EvalConfig.batch_size
    fit = help_text(model_app, "fit")
    assert "--preset <str> cpu, paper, or a preset TOML file [default: cpu]" in fit  # FitConfig
    assert "--seed <int> seed of the initial weights and the data order [default: 0]" in fit
    assert "[default: 4]" in help_text(model_app, "reproduce")  # ReproduceConfig.stress_stride
    assert "[default: auto]" in help_text(model_app, "stress")  # StressConfig.device
    assert "[default: 256]" in help_text(data_app, "generate")  # GenerateConfig's LiDAR azimuths


def test_stress_help_names_every_perturbation_it_runs():
    from mmcd_model.evaluation.perturb import PERTURBATIONS

    line = next(x for x in help_text(model_app, "stress").splitlines() if "--perturbation" in x)
    named = set(re.findall(r"[a-z_]+", line.split("<list[str]>")[1].split("(repeatable)")[0]))
    assert named == set(PERTURBATIONS)


def test_every_fit_option_is_a_setting_of_the_fit_config_tree():
    """`fit`'s options are FitConfig's own fields and its [train] settings, by name (the loader's
    workers are [train] workers); an option a preset sets is passed only when given."""
    from dataclasses import fields

    from mmcd_model.training.config import FitConfig, TrainSettings

    fit = next(cmd for cmd in model_app.registered_commands if cmd.name == "fit")
    names = set(options(fit)) - {PROGRESS, "loader_workers"}
    own = {f.name for f in fields(FitConfig)}
    trained = {f.name for f in fields(TrainSettings)}
    assert names <= own | trained and "workers" in trained
    for name in names & trained:
        assert options(fit)[name].default is None, name  # the preset decides unless given


def test_a_default_the_source_does_not_state_is_refused_not_guessed():
    with pytest.raises(ValueError, match=r"cannot read the default `tuple\(perturb"):
        defaults.declared("mmcd_model.evaluation.stress", "StressConfig.perturbations")


def test_every_long_command_takes_progress():
    seen = set()
    for _, _, cmd in commands():
        assert (cmd.name in LONG) != (cmd.name in SHORT), f"{cmd.name}: long or short?"
        info = options(cmd).get(PROGRESS)
        if cmd.name in LONG:
            assert info is not None and info.param_decls == progress_option().param_decls
            seen.add(cmd.name)
        else:
            assert info is None
    assert seen == LONG


def test_progress_bars_obey_the_switch(tmp_path):
    build_dataset(tmp_path, {"overtaking": [True, False]})
    runner = CliRunner()
    shown = runner.invoke(data_app, ["verify", str(tmp_path), "--progress"])
    hidden = runner.invoke(data_app, ["verify", str(tmp_path), "--no-progress"])
    left_out = runner.invoke(data_app, ["verify", str(tmp_path)])  # stderr is no terminal here
    assert shown.exit_code == hidden.exit_code == left_out.exit_code == 0
    assert re.search(r"verify \S+ shards: .*shard/s", shown.output), shown.output
    assert "verify trials" in shown.output
    assert hidden.output == left_out.output == f"{tmp_path}: ok\n"
    assert progress.enabled() is False  # the switch is set only while a command runs


def test_the_switch_nests_and_restores():
    with progress.shown(True):
        assert progress.enabled()
        with progress.shown(False):
            assert not progress.enabled() and progress.bar(range(3), desc="x", unit="u").disable
        assert progress.enabled()
    assert progress.bar(range(3), desc="x", unit="u", here=False).disable


def test_ingest_lists_and_checks_the_formats_discovery_knows(tmp_path):
    text = help_text(data_app, "ingest")
    assert f"force a source format: {', '.join(FORMATS)}" in text
    res = CliRunner().invoke(
        data_app, ["ingest", str(tmp_path), "--out", str(tmp_path / "ds"), "--format", "bag"]
    )
    assert res.exit_code == USAGE and res.output.strip() == (
        f"error: --format 'bag': expected one of {', '.join(FORMATS)}"
    )


def test_help_loads_no_heavy_library():
    """`--help` of every command, in a fresh interpreter: no torch, scikit-learn or Open3D."""
    code = (
        "import sys\n"
        "from typer.testing import CliRunner\n"
        "from cli.data import app as d\n"
        "from cli.model import app as m\n"
        "for app in (d, m):\n"
        "    for cmd in app.registered_commands:\n"
        "        assert CliRunner().invoke(app, [cmd.name, '--help']).exit_code == 0\n"
        "print(sorted(k for k in ('torch', 'sklearn', 'open3d', 'matplotlib') if k in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]", done.stderr


def test_a_new_command_without_register_would_be_caught():
    app = typer.Typer()
    app.command("bare")(lambda: None)
    assert not getattr(app.registered_commands[0].callback, "registered", False)
