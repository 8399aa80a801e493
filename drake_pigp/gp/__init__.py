"""GP core (JAX, float64; never imports pydrake)."""

from drake_pigp.gp.linalg import CholeskyError, JitterWarning, cho_solve, cholesky, logdet_from_cholesky
from drake_pigp.gp.optimize import RestartResult, minimize_restarts
