"""`mmcd-data`: generate, show, ingest, split, probe, verify, info. Thin: each command parses its
arguments into its module's frozen config and calls that module's `run(cfg)`.

Commands import their library module when they run, not here, so `--help` and a bad option do
not wait for Open3D or matplotlib to load; the edges still point down (docs/architecture.md §2)."""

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

app = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__)
app.command("generate")(data_generate.generate)
app.command("show")(data_show.show)
app.command("ingest")(data_ingest.ingest)
app.command("split")(data_split.split)
app.command("probe")(data_probe.probe)
app.command("verify")(data_verify.verify)
app.command("info")(data_info.info)

if __name__ == "__main__":
    app()
