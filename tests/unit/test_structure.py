"""The package's layering and the device bundles' contracts (issue #17 item 3)."""

from __future__ import annotations

import ast
from pathlib import Path
from types import SimpleNamespace

import pytest

import iiwa_comanip
from iiwa_comanip.errors import HardwareError
from iiwa_comanip.runtime.hardware import Devices
from iiwa_comanip.sim.mock_hardware import Injector, MockDevices, inject

PACKAGE = Path(iiwa_comanip.__file__).parent


def _imports(source: str, module: str) -> list[tuple[int, str]]:
    """Every module the code of ``module`` imports, anywhere in it (absolute names, relative imports
    resolved; ``from a import b`` gives ``a`` and ``a.b``), with its line."""
    parts = module.split(".")
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(parts[:len(parts) - node.level] + ([base] if base else []))
            found.append((node.lineno, base))
            found += [(node.lineno, f"{base}.{a.name}") for a in node.names]
    return found


def _module_imports(file: Path) -> list[tuple[int, str]]:
    module = ".".join(file.relative_to(PACKAGE.parent).with_suffix("").parts)
    return _imports(file.read_text(), module)


def _is_sim(name: str) -> bool:
    return name == "iiwa_comanip.sim" or name.startswith("iiwa_comanip.sim.")


def test_runtime_never_imports_sim() -> None:
    files = sorted((PACKAGE / "runtime").rglob("*.py"))
    assert len(files) >= 10
    bad = [f"{f.relative_to(PACKAGE)}:{line}: {name}" for f in files for line, name in _module_imports(f)
           if _is_sim(name)]
    assert bad == []


def test_import_scan_sees_lazy_and_relative_imports() -> None:
    """The scan above catches an import inside a function, relative or not (the check can fail)."""
    names = {n for _, n in _module_imports(PACKAGE / "runtime" / "daemon.py")}
    assert "iiwa_comanip.runtime.controller.build_controller" in names     # imported inside a method
    lazy = "def f():\n    from ..sim import plant\n    import iiwa_comanip.sim.arms\n"
    found = _imports(lazy, "iiwa_comanip.runtime.probe")
    assert [n for _, n in found if _is_sim(n)] == ["iiwa_comanip.sim", "iiwa_comanip.sim.plant",
                                                   "iiwa_comanip.sim.arms"]
    assert not _is_sim("iiwa_comanip.simulate") and _is_sim("iiwa_comanip.sim")


class _Log:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def closer(self, name: str, fail: bool = False):
        def fn(*args, **kwargs):
            self.calls.append(name)
            if fail:
                raise OSError(f"{name} failed")
            return SimpleNamespace(states=())
        return fn


def _bundle(cls, log: _Log, **extra):
    def dev(name: str, method: str, fail: bool = False):
        return SimpleNamespace(**{method: log.closer(name, fail)})

    drives = SimpleNamespace(shutdown=log.closer("drives shutdown"), close=log.closer("drives close"))
    return cls(bus=dev("CAN bus", "shutdown"), drives=drives, arm_link=dev("arm link", "close", fail=True),
               leds=dev("LEDs", "close"), audio=dev("audio", "close"), mode="x",
               pose_receiver=dev("pose stream", "close"), **extra)


def test_devices_close_drives_first_bus_last_and_go_on_after_an_error() -> None:
    log = _Log()
    _bundle(Devices, log).close()
    assert log.calls == ["drives shutdown", "drives close", "pose stream", "arm link", "LEDs", "audio", "CAN bus"]


def test_mock_devices_close_order() -> None:
    """The mock world and drives stop after the master disabled its drives; their bus goes last."""
    log = _Log()
    hw = _bundle(MockDevices, log, mock_bus=SimpleNamespace(shutdown=log.closer("mock CAN bus")),
                 mock_drives=SimpleNamespace(stop=log.closer("mock drives")))
    hw.world = SimpleNamespace(stop=log.closer("mock world"))
    hw.close()
    assert log.calls == ["drives shutdown", "drives close", "mock world", "mock drives", "pose stream", "arm link",
                         "LEDs", "audio", "CAN bus", "mock CAN bus"]


def test_inject_refuses_real_devices() -> None:
    with pytest.raises(HardwareError, match="only with --hw mock"):
        inject(_bundle(Devices, _Log()), "push")


def test_injector_applies_each_injection_once_when_due() -> None:
    world = SimpleNamespace(arm_link_enabled=True, constant_wrench=(0.0, 0.0, 0.0))
    log = _Log()
    hw = _bundle(MockDevices, log, mock_drives=SimpleNamespace())
    hw.world = world
    hw.drives.config = SimpleNamespace(node_ids=(1, 2, 3, 4))
    inj = Injector((("push", 2.0), ("arm-link-cut", 1.0)))
    runtime = SimpleNamespace(hw=hw)
    inj(runtime, 0.5)
    assert world.arm_link_enabled and world.constant_wrench == (0.0, 0.0, 0.0)
    inj(runtime, 1.0)
    assert not world.arm_link_enabled and world.constant_wrench == (0.0, 0.0, 0.0)
    world.arm_link_enabled = True
    inj(runtime, 2.5)
    assert world.arm_link_enabled and world.constant_wrench == (60.0, 0.0, 0.0)
    assert inj.pending == []
