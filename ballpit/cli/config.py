"""`ballpit config show`."""

from __future__ import annotations

import typer

from ballpit.cli.common import ConfigFiles, Overrides

app = typer.Typer(help="Show and check configuration.", no_args_is_help=True)


@app.command("show")
def config_show(overrides: Overrides = None, config: ConfigFiles = None) -> None:
    """Print the resolved config (defaults, then YAML files, then overrides) as YAML, once the
    files it names (weights, demos, mesh, detector, segmenter) are found to be there and of their kind."""
    import yaml

    from ballpit.config import load_config
    from ballpit.stages.preflight import check_files

    cfg = load_config(config or [], overrides or [])
    check_files(cfg)
    typer.echo(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False).rstrip())


