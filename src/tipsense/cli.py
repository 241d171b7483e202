"""The `tipsense` command line. The verbs live in ``tipsense.commands`` (one module per area)."""

from .commands import app

if __name__ == "__main__":  # pragma: no cover
    app()
