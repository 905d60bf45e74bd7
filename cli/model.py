"""`mmcd-model`: fit (teacher or KD student), eval, reproduce, stress, drive (closed loop).
Thin: arguments → frozen config → the module's `run(cfg)`. Each command imports its library
module when it runs, so `--help` does not wait for torch to load (docs/architecture.md §2); each
joins the app through cli/command.py, under the conventions of docs/cli.md."""

import typer

from cli import model_commands, model_drive
from cli.command import register

app = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__)
register(app, "fit", model_commands.fit)
register(app, "eval", model_commands.evaluate)
register(app, "reproduce", model_commands.reproduce)
register(app, "stress", model_commands.stress)
register(app, "drive", model_drive.drive)

if __name__ == "__main__":
    app()
