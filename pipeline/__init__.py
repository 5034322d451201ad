"""StressDream robust policy improvement pipeline."""

import warnings as _warnings

# peft (LoRA fine-tuning of Ctrl-World) warns at import, through transformers and lerobot too, that
# it will drop this transformers version; it works with it, and the warning would break the
# one-line error messages of the command line.
_warnings.filterwarnings("ignore", message=r"Support for Transformers < .* is deprecated in PEFT",
                         category=FutureWarning)

__version__ = "0.1.0"
