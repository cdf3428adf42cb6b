"""Credit assignment: the semivalue kernels (`semivalues`), coalition games valued by the model
or Q (`games`), the credit mode a run uses (`modes`) and the credit's base and extensions
(`extensions`)."""
