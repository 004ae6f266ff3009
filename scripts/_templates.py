"""Shared by the diagnostic scripts: an object's template as ``posematcher evaluate`` would use it."""
from __future__ import annotations

from pathlib import Path


def cached_template(templates: str | Path | None, ref, obj_id: int, model, weights_id: str):
    """``templates/obj_<id>.safetensors`` (an evaluate output's ``templates/``) when evaluate would reuse it for
    ``model``'s weights and recorded template settings, else a template built the same way from the reference split
    ``ref`` (a :class:`posematcher.data.bop.BopDataset`) and not written (:func:`posematcher.eval.evaluate.template_for`)."""
    from posematcher.eval.evaluate import EvalConfig, template_for
    from posematcher.pose import ReferenceViews

    cfg = EvalConfig()
    path = Path(templates) / f"obj_{obj_id:06d}.safetensors" if templates else None
    return template_for(ReferenceViews.from_bop(ref, obj_id, cfg.ref_split), path, cfg.template_config(model), model,
                        weights_id, save=False)
