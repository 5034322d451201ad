"""One module per stage; each is a thin ``run(cfg, ctx) -> dict`` over ``pipeline/``."""
