"""
Control strategies of the paper: GPC, IDC and SMC, behind one interface.

``make_controller(name, model, dt, **params)`` builds one by name from
:data:`CONTROLLERS`; every controller has ``reset(state)`` and
``step(state, reference) -> torques (4,)``.
"""

from redpar_ros.controllers.base import COMMON_PARAMS, Controller, ParameterError, ParamSpec
from redpar_ros.controllers.idc import IDC
from redpar_ros.controllers.smc import SMC

CONTROLLERS = {'idc': IDC, 'smc': SMC}

try:  # GPC needs osqp; it registers itself when its module exists
    from redpar_ros.controllers.gpc import GPC
    CONTROLLERS['gpc'] = GPC
except ImportError as _exc:  # pragma: no cover - reported by make_controller
    _GPC_IMPORT_ERROR = _exc

__all__ = ['CONTROLLERS', 'make_controller', 'Controller', 'ParameterError', 'ParamSpec',
           'COMMON_PARAMS', 'IDC', 'SMC']


def make_controller(name, model, dt=None, **params):
    """
    Build the controller ``name`` (gpc, idc or smc) with validated ``params``.

    Raises
    ------
    ParameterError
        For an unknown strategy name or a bad parameter.

    """
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ParameterError(f'unknown strategy {name!r}; known: '
                             f"{', '.join(sorted(CONTROLLERS))}") from None
    return cls(model, dt, **params)
