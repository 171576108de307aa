"""Modules that are also their main function: ``ksbcore.shear`` and ``ksbcore.correct``.

The public contract fixes ``ksbcore.shear(corrected)`` and
``ksbcore.correct(galaxies, psf, ...)`` as functions, and their modules carry
the same names.  Binding the functions over the modules in the package would
shadow them (``import ksbcore.shear as m`` would give the function).  Instead
each module's class becomes :class:`CallableModule`: ``ksbcore.shear`` *is*
the module, and calling it calls the module's function of the same name.
"""

import inspect
import sys
import types

__all__ = ["CallableModule", "make_callable"]


class CallableModule(types.ModuleType):
    """A module whose call is its function named as the module's last part."""

    @property
    def _function(self):
        return getattr(self, self.__name__.rpartition(".")[2])

    def __call__(self, *args, **kwargs):
        return self._function(*args, **kwargs)

    @property
    def __signature__(self):
        return inspect.signature(self._function)


def make_callable(module_name):
    """Make the module ``module_name`` (already in ``sys.modules``) callable."""
    sys.modules[module_name].__class__ = CallableModule
