"""pipelines.memory: numpy's huge-page advice is turned off through a private switch, used only where it exists."""

from __future__ import annotations

import numpy as np
import pytest

from pipelines import memory


@pytest.fixture
def hugepage_state():
    """numpy's advice as it was, restored after the test (other tests run in this process)."""
    core = np._core.multiarray
    before = core._get_madvise_hugepage()
    yield core
    core._set_madvise_hugepage(before)


def test_the_locked_numpy_has_the_switch_and_the_tuning_turns_the_advice_off(hugepage_state):
    # a numpy without it would silently keep the advice on (maneuvers 6.3 s instead of 0.9 s at full scale):
    # this test names the loss when numpy is upgraded
    assert callable(getattr(hugepage_state, memory.HUGEPAGE_SWITCH, None)), f"numpy {np.__version__}"
    hugepage_state._set_madvise_hugepage(True)
    memory.tune_process_memory()
    assert hugepage_state._get_madvise_hugepage() is False


def test_a_numpy_without_the_switch_is_no_error_and_keeps_its_advice(hugepage_state, monkeypatch):
    monkeypatch.setattr(memory, "HUGEPAGE_SWITCH", "_a_switch_this_numpy_does_not_have")
    hugepage_state._set_madvise_hugepage(True)
    memory.tune_process_memory()  # no AttributeError
    assert hugepage_state._get_madvise_hugepage() is True
