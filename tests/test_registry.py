import pytest

from mtr_kinematic.utils.class_registry import Registry


class A:  # noqa: D101
    pass


class B:  # noqa: D101
    pass


def test_registry_rejects_duplicates_and_is_idempotent():
    reg = Registry("thing", {"A": A})
    reg.register(A)  # same object: no-op
    assert reg["A"] is A
    with pytest.raises(KeyError, match="already registered"):
        reg["A"] = B
    reg.register(B)
    assert sorted(reg) == ["A", "B"]


def test_registry_lookup_error_lists_allowed():
    reg = Registry("motion decoder", {"A": A})
    with pytest.raises(KeyError, match=r"allowed values: \['A'\]"):
        reg.get_checked("Nope")
