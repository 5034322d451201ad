"""``stage=train_critic``: train the embedded safety-margin critic on ``wm_train``
(:func:`pipeline.critics.train_margin.fit`), or prepare a pretrained one (``critic=xclip`` /
``critic=qwen_vl``: the model is loaded once to check it, and ``critic.pt`` records where it is
and its prompts; nothing is trained): the ``fit`` hook of ``critic=<name>`` in
:data:`pipeline.critics.CRITICS`.

Writes ``critic.pt`` (``{"format": "pipeline.safety_margin_critic/1", "spec", "state_dict"}``;
load with ``pipeline.critics.load_critic``), ``metrics.json`` (held-out margin error near
the disc, frame and episode failure accuracy) and ``train_log.parquet``.
"""

from __future__ import annotations


def run(cfg, ctx) -> dict:
    from pipeline.critics import CRITICS

    return CRITICS.get(cfg.critic.name).load("fit")(cfg, ctx)
