"""Import a recipe script (``recipes/<name>.py``) as a module, for the recipe tests: the package's
one recipe loader (``pact_rl.cli.load_recipe``, also behind ``pact-rl train-*``)."""

from pact_rl.cli import load_recipe

__all__ = ["load_recipe"]
