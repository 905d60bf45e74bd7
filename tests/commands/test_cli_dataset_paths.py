"""One dataset-path type for every command (cli/dataset_paths.py, docs/cli.md §2).

Every argument or option of both typer apps that names a dataset, a case folder or a split is of
the type, found by introspection, so a new command with a `Path`-typed dataset option fails here;
and every command that has one runs on an s3:// dataset, against the real S3 server of
tests/support/s3_server.py, without typer's `Path` turning `s3://b/p` into the local `s3:/b/p`."""

from __future__ import annotations

import inspect
import json
import re
import typing
from collections.abc import Callable
from pathlib import Path

import pytest
import typer
from support.model_fixtures import tiny_preset
from support.s3_server import BUCKET
from support.synthetic_trial import make_trial
from typer.testing import CliRunner

from cli.data import app as data_app
from cli.dataset_paths import is_dataset_parameter, resolve
from cli.model import app as model_app
from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.mcap.trial_io import write_trial

pytestmark = pytest.mark.usefixtures("one_torch_thread")

APPS = {"mmcd-data": data_app, "mmcd-model": model_app}
# What an option names a dataset by, when it is not of the type: its name or its help.
DATASET_NAMES = {"dataset", "data", "datasets", "case", "case_folder", "split_folder"}
DATASET_HELP = re.compile(r"dataset|case folder|split folder|test split|split of|s3://", re.I)
# Options that match the rule above but name no dataset, each with the reason.
NOT_DATASETS = {
    ("split", "case"): "a case name (A, B, C, D), not a folder",
    ("probe", "case"): "a case name (A, B, C, D), not a folder",
    ("probe", "cards"): "a switch: whether the case and dataset cards get the Probe section",
}
MANGLED = re.compile(r"s3:/(?!/)")  # what Path("s3://b/p") prints as
BAR = re.compile(r"(epoch 1/1|eval A): .*\[\d\d:\d\d")  # a tqdm bar of fit / eval (`--progress`)


def parameters(app: typer.Typer):
    """(command, parameter, typer ParameterInfo) of every parameter of every command."""
    for cmd in app.registered_commands:
        fn = inspect.unwrap(cmd.callback)  # through cli/command.py's wrapper
        hints = typing.get_type_hints(fn, include_extras=True)
        for name, p in inspect.signature(fn).parameters.items():
            info = p.default
            for extra in getattr(hints.get(name), "__metadata__", ()):  # Annotated[..., Option()]
                info = extra if isinstance(extra, typer.models.ParameterInfo) else info
            yield cmd.name, name, info


def untyped_dataset_parameters(app: typer.Typer) -> list[str]:
    """Parameters that look like a dataset location but are not of the type."""
    bad = []
    for command, name, info in parameters(app):
        if is_dataset_parameter(info) or (command, name) in NOT_DATASETS:
            continue
        if name in DATASET_NAMES or DATASET_HELP.search(getattr(info, "help", None) or ""):
            bad.append(f"{command} {name}")
    return bad


def dataset_commands() -> set[str]:
    return {
        f"{prog} {command}"
        for prog, app in APPS.items()
        for command, _, info in parameters(app)
        if is_dataset_parameter(info)
    }


def test_every_dataset_parameter_is_of_the_one_type():
    for app in APPS.values():
        assert untyped_dataset_parameters(app) == []


def test_a_path_typed_dataset_option_is_caught():
    """The check above can fail: a command taking its case folder as a `Path` is found."""
    app = typer.Typer()

    @app.command("new")
    def new(data: Path = typer.Option(..., help="case folder to read")) -> None: ...

    @app.command("other")
    def other(where: str = typer.Option(..., help="an s3:// prefix or a folder")) -> None: ...

    assert untyped_dataset_parameters(app) == ["new data", "other where"]


def test_every_command_with_a_dataset_parameter_has_its_s3_run_below():
    assert dataset_commands() == set(S3_RUNS), "add the command's s3:// run to S3_RUNS"


def test_the_resolver_keeps_urls_and_checks_local_folders(tmp_path):
    assert resolve(f"s3://{BUCKET}/ds/", True) == f"s3://{BUCKET}/ds"  # no request is sent
    assert resolve(str(tmp_path), True) == str(tmp_path)
    assert resolve(str(tmp_path / "new"), False) == str(tmp_path / "new")  # ingest --out
    for bad, message in (
        ("gs://b/ds", "only s3:// URLs"),
        ("s3://", "name a bucket and a prefix"),
        (str(tmp_path / "nope"), "not a folder (no such path)"),
    ):
        with pytest.raises(UserError, match=re.escape(message)):
            resolve(bad, True)


# --- every command on an s3:// dataset -----------------------------------------------------------
URL = f"s3://{BUCKET}/paths"
SCENARIOS = ("left_turn", "overtaking")


def test_every_dataset_command_runs_on_s3(s3, module_tmp_path, monkeypatch):
    """Each command in S3_RUNS on s3://BUCKET/paths, in the order a user runs them; each succeeds,
    names the URL as given and never the mangled `s3:/…`, and writes nothing to a local `s3:`."""
    monkeypatch.chdir(module_tmp_path)  # a mangled URL would be a folder `s3:` here
    src = module_tmp_path / "src"
    for scenario in SCENARIOS:
        for i in range(2):
            tid = schema.trial_id(scenario, i)
            write_trial(
                make_trial(n_frames=4, trial_id=tid, scenario=scenario, n_points=64),
                src / schema.TRIAL_FILE.format(trial_id=tid),
            )
    root = module_tmp_path
    tiny_preset(root / "tiny.toml", epochs=1, batch_size=4)
    ran = []
    for name, (app, make_args, check) in S3_RUNS.items():
        for args in make_args(root):
            res = CliRunner().invoke(app, args)
            assert res.exit_code == 0, f"{name}: {res.output}"
            assert not MANGLED.search(res.output), f"{name}: {res.output}"
        check(s3, root, res.output)
        ran.append(name)
    assert not (root / "s3:").exists()
    assert ran == list(S3_RUNS)


def _ingest(root):
    yield ["ingest", str(root / "src"), "--out", URL, "--min-shards", "2", "--no-progress"]


def _split(root):
    # C-solo too: `reproduce --grid main` trains C, D, A and C-solo
    yield ["split", URL, "--case", "A", "--case", "C", "--case", "D", "--train", "1", "--test", "1"]
    yield ["split", URL, "--case", "C", "--solo", "--no-probe"]


def _fit(root):
    yield [
        "fit",
        *(
            "--data",
            f"{URL}/cases/A",
            "--out",
            str(root / "run"),
            "--preset",
            str(root / "tiny.toml"),
        ),
        *("--val-trials", "0", "--device", "cpu", "--progress"),
    ]


def _check_ingest(fs, root, output):
    assert output.startswith(f"{URL}: 4 trials") and fs.exists(f"{BUCKET}/paths/{schema.MANIFEST}")


def _check_split(fs, root, output):
    for case in ("A", "C", "D", "C-solo"):
        assert fs.exists(f"{BUCKET}/paths/{schema.CASES_DIR}/{case}/{schema.MANIFEST}")
    probe = f"{URL}/{schema.CASES_DIR}/C/probe.json"  # split probes case C when it builds it
    assert fs.exists(probe.removeprefix("s3://"))


def _check_info(fs, root, output):
    lines = output.splitlines()
    assert lines[0] == f"dataset {URL}" and any(ln.startswith("C-solo ") for ln in lines)


def _check_probe(fs, root, output):
    assert output.strip().splitlines()[-1] == f"wrote {URL}/{schema.CASES_DIR}/A/probe.json"
    saved = json.loads(fs.cat_file(f"{BUCKET}/paths/{schema.CASES_DIR}/A/probe.json"))
    assert saved["case"] == "A"


def _check_verify(fs, root, output):
    assert output.strip() == f"{URL}: ok", output


def _check_fit(fs, root, output):
    assert (root / "run" / "best.pt").is_file() and BAR.search(output), output
    assert json.loads((root / "run" / schema.RESOLVED_CONFIG).read_text())["fit"]["data"] == (
        f"{URL}/cases/A"
    )


def _check_eval(fs, root, output):
    assert BAR.search(output), output
    metrics = json.loads((root / "run" / "metrics.json").read_text())
    assert metrics["data"] == f"{URL}/cases/A/test" and metrics["case"] == "A"


def _check_stress(fs, root, output):
    stressed = json.loads((root / "stress" / "stress.json").read_text())
    assert stressed["data"] == f"{URL}/cases/A/test"


def _check_reproduce(fs, root, output):
    results = json.loads((root / "runs" / "results.json").read_text())
    assert results["data"] == URL and set(results["runs"]) == {"C", "D", "A", "C-solo"}
    assert results["runs"]["A"]["overall"]["ir"] is not None


S3_RUNS: dict[str, tuple[typer.Typer, Callable, Callable]] = {
    "mmcd-data ingest": (data_app, _ingest, _check_ingest),
    "mmcd-data split": (data_app, _split, _check_split),
    "mmcd-data info": (data_app, lambda root: [["info", URL]], _check_info),
    "mmcd-data verify": (data_app, lambda root: [["verify", URL]], _check_verify),
    "mmcd-data probe": (data_app, lambda root: [["probe", URL, "--case", "A"]], _check_probe),
    "mmcd-model fit": (model_app, _fit, _check_fit),
    "mmcd-model eval": (
        model_app,
        lambda root: [
            ["eval", "--ckpt", str(root / "run" / "best.pt"), "--data", f"{URL}/cases/A/test"]
            + ["--device", "cpu", "--progress"]
        ],
        _check_eval,
    ),
    "mmcd-model stress": (
        model_app,
        lambda root: [
            ["stress", "--ckpt", str(root / "run" / "best.pt"), "--data", f"{URL}/cases/A/test"]
            + ["--out", str(root / "stress"), "--perturbation", "dropout", "--device", "cpu"]
        ],
        _check_stress,
    ),
    "mmcd-model reproduce": (
        model_app,
        lambda root: [
            ["reproduce", "--data", URL, "--out", str(root / "runs")]
            + ["--preset", str(root / "tiny.toml"), "--epochs", "1", "--device", "cpu"]
            + [
                "--drive-trials",
                "0",
            ]  # the closed loop reads no dataset (tests/model/evaluation/test_reproduce.py)
        ],
        _check_reproduce,
    ),
}
