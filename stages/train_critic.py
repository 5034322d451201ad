"""``stage=train_critic``: train the embedded safety-margin critic on ``wm_train``
(:func:`pipeline.critics.train_margin.fit`), or prepare a pretrained one (``critic=xclip`` /
``critic=qwen_vl``: the model is loaded once to check it, and ``critic.pt`` records where it is
and its prompts; nothing is trained).

Writes ``critic.pt`` (``{"format": "pipeline.safety_margin_critic/1", "spec", "state_dict"}``;
load with ``pipeline.critics.load_critic``), ``metrics.json`` (held-out margin error near
the disc, frame and episode failure accuracy) and ``train_log.parquet``.
"""

from __future__ import annotations


def run(cfg, ctx) -> dict:
    from pipeline.errors import UserError

    c = cfg.critic
    if c.name == "xclip":
        from pipeline.critics.xclip import prepare

        return prepare(c, ctx.out)
    if c.name == "qwen_vl":
        from pipeline.critics.qwen_vl import prepare

        return prepare(cfg, ctx.out)
    if c.name != "safety_margin":
        raise UserError(f"stage=train_critic trains critic=safety_margin; critic={c.name} is pretrained (nothing to train)")
    from pipeline.critics.train_margin import fit

    return fit(cfg, ctx)
