"""The one formatter of config validation errors (synth.core.errors.validation_message)."""

import pytest
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from synth.core.errors import validation_message


class _Inner(BaseModel):
    model_config = ConfigDict(extra="forbid")
    tau: float = Field(gt=0)


class _Outer(BaseModel):
    model_config = ConfigDict(extra="forbid")
    inner: _Inner
    n: int = 1


def _errors(data: dict) -> list[dict]:
    with pytest.raises(ValidationError) as caught:
        _Outer.model_validate(data)
    return caught.value.errors()


def test_each_bad_field_is_named_with_its_value_and_unknown_keys_get_the_hint():
    errors = _errors({"inner": {"tau": -1, "colour": 2}, "n": "x"})
    message = validation_message(errors, "f.toml", unknown_hint=lambda loc: f"; allowed keys of {loc[0]}: tau")
    assert message.startswith("f.toml: ")
    parts = message.removeprefix("f.toml: ").split("; ")
    assert "inner.tau: Input should be greater than 0 (got -1)" in parts
    assert "inner.colour: unknown key 'colour'" in parts
    assert "allowed keys of inner: tau" in parts
    assert any(p.startswith("n: ") and "(got 'x')" in p for p in parts)


def test_tags_are_dropped_repeats_merged_and_the_rest_counted():
    errors = [{"loc": ("a", "int", "b"), "msg": "Value error, bad", "type": "value_error", "input": 1}] * 2 + \
        [{"loc": (f"k{i}",), "msg": "bad", "type": "value_error", "input": i} for i in range(4)]
    message = validation_message(errors, "s", keep=lambda part: part != "int", limit=3)
    assert message == "s: a.b: bad (got 1); k0: bad (got 0); k1: bad (got 1); and 2 more"
