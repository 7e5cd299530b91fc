"""The pressure solve: the generic relaxed-Jacobi core (knows nothing of SPH), the solver
methods behind one registry (relaxed Jacobi, conjugate gradients), the IISPH operator, the solver
settings and the three source terms (DI, VD, VD+PS)."""

from .config import SOLVES, SolverConfig, SolveSpec
from .iisph import IISPHOperator
from .jacobi import JacobiSettings, SolveInfo, relaxed_jacobi
from .problem import PressureProblem
from .solvers import SOLVERS, SolveResult, get_solver, register_solver
from .source_terms import SOURCE_TERMS, SourceTerm, Update, get_source_term, register_source_term

__all__ = [
    "IISPHOperator", "JacobiSettings", "PressureProblem", "SOLVERS", "SOLVES", "SolveResult", "SOURCE_TERMS", "SolveInfo", "SolveSpec",
    "SolverConfig", "SourceTerm", "Update", "get_source_term", "get_solver", "register_solver",
    "register_source_term", "relaxed_jacobi",
]
