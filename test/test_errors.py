"""Every exception and warning class of elirl_ros derives from one base; core's public names."""

import importlib
import inspect
import pkgutil
import subprocess
import sys

import pytest

import elirl_ros
from elirl_ros.core.errors import ElirlError, ElirlWarning


def _modules():
    for info in pkgutil.walk_packages(elirl_ros.__path__, 'elirl_ros.'):
        if info.name.endswith('__main__'):
            continue
        try:
            yield importlib.import_module(info.name)
        except ImportError as exc:      # a ROS-only module without rclpy/elirl_msgs
            if 'rclpy' not in str(exc) and 'elirl_msgs' not in str(exc):
                raise


def test_every_exception_and_warning_class_has_the_package_base():
    found, bad = [], []
    for module in _modules():
        for name, cls in vars(module).items():
            if (inspect.isclass(cls) and issubclass(cls, BaseException)
                    and cls.__module__ == module.__name__):
                found.append(f'{module.__name__}.{name}')
                base = ElirlWarning if issubclass(cls, Warning) else ElirlError
                if not issubclass(cls, base):
                    bad.append(f'{module.__name__}.{name} (bases {cls.__mro__[1:]})')
    assert len(found) >= 20, found
    assert not bad, f'not derived from ElirlError / ElirlWarning: {bad}'


def test_the_builtin_kind_is_kept():
    """``except ValueError`` / ``FileExistsError`` still catch what they caught."""
    from elirl_ros.bag.mcap_io import BagError, BagExistsError
    from elirl_ros.core.base import ConvergenceWarning, FitError
    from elirl_ros.core.io import StateFileError
    from elirl_ros.engine import KnowledgeBaseError, UnknownTaskError
    assert issubclass(BagExistsError, FileExistsError) and issubclass(BagError, ValueError)
    assert issubclass(StateFileError, ValueError) and issubclass(FitError, RuntimeError)
    assert issubclass(KnowledgeBaseError, ValueError) and issubclass(UnknownTaskError, KeyError)
    assert issubclass(ConvergenceWarning, UserWarning)
    with pytest.raises(ElirlError, match='nope'):
        raise BagExistsError('nope')


def test_errors_module_imports_nothing_heavy():
    code = ('import sys; import elirl_ros.core.errors; '
            'print(sorted(m for m in ("numpy", "scipy", "rclpy") if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '[]'


def test_core_exports_its_public_names_lazily():
    code = ('import sys; import elirl_ros.core as c; before = "scipy" in sys.modules; '
            'from elirl_ros.core import ELIRL, MaxEntIRL, TabularMDP, ElirlError; '
            'import elirl_ros.core.elirl as e; '
            'assert ELIRL is e.ELIRL and all(hasattr(c, n) for n in c.__all__); '
            'print(before, sorted(c.__all__) == c.__all__, len(c.__all__))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ['False', 'True', '14']
    import elirl_ros.core as core
    with pytest.raises(AttributeError, match='no attribute'):
        core.NoSuchThing
