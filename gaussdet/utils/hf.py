"""Loading a model through transformers, with what fails said in one line."""

from __future__ import annotations

from gaussdet.errors import GaussDetError
from gaussdet.utils.torch_pair import pair_problem


def load_pretrained(title: str, model: str, load, role: str = "detector", extra: str = "detectors"):
    """Run ``load()`` (the transformers ``from_pretrained`` calls of one backend) and turn
    a missing package or an unreadable model into one line that names the model.
    ``role`` / ``extra``: what the model is in a run and the optional extra that installs it."""
    try:
        import transformers  # noqa: F401  (optional dependency)
    except ImportError:
        raise GaussDetError(f"the {title} {role} needs transformers: pip install 'gaussdet[{extra}]'") from None
    try:
        return load()
    except (ImportError, RuntimeError) as e:
        if "torchvision" not in str(e) and getattr(e, "name", None) != "torchvision":
            raise
        raise GaussDetError(pair_problem() or f"the {title} processor needs torchvision, the build paired with "
                            f"your torch: see the README's install matrix ({e})") from None
    except (OSError, ValueError) as e:
        raise GaussDetError(f"cannot load {title} from '{model}' ({type(e).__name__}: {e})") from None


def hf_model(title: str, model: str, model_class: str, processor_class: str, model_obj=None, processor=None,
             device: str | None = None, role: str = "detector", extra: str = "detectors"):
    """A transformers backend's (model, processor): given, or loaded from ``model`` (a local
    path or a hub name) by the named transformers classes (:func:`load_pretrained`); in
    eval mode, on ``device`` when given."""
    if model_obj is None:
        def load():
            import transformers  # optional extra

            return (getattr(transformers, model_class).from_pretrained(model),
                    getattr(transformers, processor_class).from_pretrained(model))

        model_obj, processor = load_pretrained(title, model, load, role=role, extra=extra)
    model_obj = model_obj.eval()
    if device:
        model_obj.to(device)
    return model_obj, processor
