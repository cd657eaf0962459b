"""The friction law of each friction contact of the DCT: CL1, CL2 and the S2 cone.

`FrictionLaws(cl1=..., cl2=..., cone=...)` holds one `_friction` law per contact (default:
`Exact()` everywhere, the reference). The cone's law governs speed synchronisation only: the
synchroniser's other stages are geometric (ring unblocking, indexing and the dog-clutch lock
stay events), the chamfer friction bands stay exact and the free-fly cone drag is viscous.
`friction_laws(spec)` reads what `simulate(..., friction=spec)` and the CLI's `--friction`
accept.
"""

from __future__ import annotations

import equinox as eqx

from ..hybrid import AbstractFrictionLaw, Exact, Smoothed, parse_friction_law

CONTACTS: tuple[str, ...] = ("cl1", "cl2", "cone")
"""The contacts whose law can be chosen, in the order of the couplings (CL1, CL2, S2)."""


class FrictionLaws(eqx.Module):
    """One friction law per contact (`CONTACTS`); `FrictionLaws.every(law)` gives all the same."""

    cl1: AbstractFrictionLaw = Exact()
    cl2: AbstractFrictionLaw = Exact()
    cone: AbstractFrictionLaw = Exact()

    def __check_init__(self):
        for name in CONTACTS:
            if not isinstance(getattr(self, name), AbstractFrictionLaw):
                raise ValueError(
                    f"FrictionLaws.{name}: allowed Exact() or Smoothed(...), "
                    f"got {getattr(self, name)!r}"
                )

    @classmethod
    def every(cls, law: AbstractFrictionLaw) -> FrictionLaws:
        return cls(law, law, law)

    @property
    def laws(self) -> tuple[AbstractFrictionLaw, ...]:
        return tuple(getattr(self, name) for name in CONTACTS)

    @property
    def is_exact(self) -> bool:
        return not any(law.is_smoothed for law in self.laws)

    def describe(self) -> str:
        """`exact`, one law for all (`smoothed:0.1`), or `cl1=...,cl2=...,cone=...`."""
        texts = [law.describe() for law in self.laws]
        if len(set(texts)) == 1:
            return texts[0]
        return ",".join(f"{n}={t}" for n, t in zip(CONTACTS, texts, strict=True))


def friction_laws(spec=None) -> FrictionLaws:
    """`FrictionLaws` from None (all exact), a law (all contacts), a `FrictionLaws`, or text:
    `exact`, `smoothed:V[:W]` for every contact, or `cl1=LAW,cl2=LAW,cone=LAW` (contacts not
    named stay exact). ValueError naming the allowed forms otherwise."""
    if spec is None:
        return FrictionLaws()
    if isinstance(spec, FrictionLaws):
        return spec
    if isinstance(spec, AbstractFrictionLaw):
        return FrictionLaws.every(spec)
    if not isinstance(spec, str):
        raise ValueError(
            f"friction: allowed None, a law (Exact(), Smoothed(v)), FrictionLaws or text, "
            f"got {spec!r}"
        )
    if "=" not in spec:
        return FrictionLaws.every(parse_friction_law(spec))
    laws = {}
    for item in spec.split(","):
        name, _, text = item.partition("=")
        name = name.strip().lower()
        if name not in CONTACTS:
            raise ValueError(f"friction: allowed contacts {list(CONTACTS)}, got {name!r}")
        laws[name] = parse_friction_law(text)
    return FrictionLaws(**laws)


__all__ = ["CONTACTS", "Exact", "FrictionLaws", "Smoothed", "friction_laws"]
