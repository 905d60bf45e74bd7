"""`mmcd-data`: generate, show, ingest, split, probe, verify, info. Thin: each command parses its
arguments into its module's frozen config and calls that module's `run(cfg)`.

Commands import their library module when they run, not here, so `--help` and a bad option do
not wait for Open3D or matplotlib to load; the edges still point down (docs/architecture.md §2).
Each joins the app through cli/command.py, under the conventions of docs/cli.md."""

import typer

from cli import (
    data_generate,
    data_info,
    data_ingest,
    data_probe,
    data_show,
    data_split,
    data_verify,
)
from cli.command import register

app = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__)
register(app, "generate", data_generate.generate)
register(app, "show", data_show.show)
register(app, "ingest", data_ingest.ingest)
register(app, "split", data_split.split)
register(app, "probe", data_probe.probe)
register(app, "verify", data_verify.verify)
register(app, "info", data_info.info)

if __name__ == "__main__":
    app()
