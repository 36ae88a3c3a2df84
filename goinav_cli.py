"""The `goinav` command: a thin root over the four packages' own typer sub-apps (docs/architecture.md).

Each package owns its verbs in ``<package>/cli.py`` and keeps heavy imports (sapien, torch) inside
the command functions, so ``goinav --help`` and ``goinav score`` stay fast and light.
"""

from eval.cli import app as eval_app
from eval.diagnose.command import register as register_diagnose
from geomamba.cli import app as model_app
from goinav_data.cli import app as data_app
from goinav_sim.cli import app as sim_app
from goinav_sim.cli_grammar import make_app

# make_app: one line `goinav <verb>: ...` per error, exit 2 for a mistake (goinav_sim/cli_grammar.py)
app = make_app(
    name="goinav",
    help="GOI-NAV benchmark and GeoMamba-WM: simulate, generate datasets, train, evaluate, score.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.add_typer(sim_app, name="sim", help="Look at the simulator: condition sheets and scenes.")
# Data, model and evaluation verbs sit at the top level: `goinav generate`, `goinav train`, `goinav score`.
for sub in (data_app, model_app, eval_app):
    app.add_typer(sub)
register_diagnose(app)  # `goinav diagnose` (eval/diagnose/, issue 15)

if __name__ == "__main__":
    app()
