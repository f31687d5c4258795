"""Equations of a jaxpr and of every jaxpr nested in it (jit, remat, scan, custom_vjp), for tests
that assert which primitives a traced program holds."""

import jax
import jax.extend


def equations(jaxpr):
    for e in jaxpr.eqns:
        yield e
        for sub in jax.extend.core.jaxprs_in_params(e.params):
            yield from equations(sub)


def primitive_names(jaxpr) -> set[str]:
    return {e.primitive.name for e in equations(jaxpr)}


def primitive_inputs(jaxpr, name: str) -> list[tuple]:
    """Shapes of the first operand of every `name` equation, in program order."""
    return [tuple(e.invars[0].aval.shape) for e in equations(jaxpr) if e.primitive.name == name]
