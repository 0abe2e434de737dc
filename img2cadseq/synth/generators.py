"""Which generator makes synthetic part i: the hand-written families, the random one, or a mix.

- families: `families.generate_part` (part i of family FAMILIES[i % 11]), the default;
- random: `random_parts.generate_random_part`;
- mix: even indices from the families, odd indices from the random generator.

`family_names` (a subset of `families.FAMILIES`; None: all 11) narrows the family parts,
as the demo does. Every choice keeps part i a function of (seed, i, generator,
family_names) alone. `generate` drops the random parts' near-duplicates
(`random_parts.drop_near_duplicates`, first occurrence kept, family parts never dropped),
so whether part j is kept depends on parts 0..j only.
"""
from __future__ import annotations

from collections.abc import Sequence

from img2cadseq.cad.errors import InvalidInputError
from img2cadseq.cad.program import CADProgram
from img2cadseq.synth import families, random_parts

GENERATORS = ("families", "random", "mix")
DEFAULT_GENERATOR = "families"


def check_generator(generator: str) -> str:
    if generator not in GENERATORS:
        raise InvalidInputError(f"unknown generator {generator!r}; choose one of {', '.join(GENERATORS)}")
    return generator


def check_families(family_names: Sequence[str]) -> tuple[str, ...]:
    """The names as a tuple, or InvalidInputError naming the first unknown one."""
    unknown = [f for f in family_names if f not in families.FAMILIES]
    if unknown:
        raise InvalidInputError(f"unknown part family {unknown[0]!r}; known: {', '.join(families.FAMILIES)}")
    return tuple(family_names)


def source_of(index: int, generator: str) -> str:
    """'families' or 'random': the generator that makes part `index`."""
    check_generator(generator)
    if generator == "mix":
        return "families" if index % 2 == 0 else "random"
    return generator


def part_name(index: int, seed: int = 0, generator: str = DEFAULT_GENERATOR,
              family_names: Sequence[str] | None = None) -> str:
    if source_of(index, generator) == "random":
        return random_parts.part_name(index, seed)
    return families.part_name(index, seed, family_names)


def generator_of(name: str) -> str | None:
    """'families' or 'random' for a generated part's name, None for any other id."""
    if random_parts.is_random_name(name):
        return "random"
    return "families" if families.family_of(name) else None


def generate_part(index: int, seed: int = 0, generator: str = DEFAULT_GENERATOR,
                  family_names: Sequence[str] | None = None) -> CADProgram:
    if source_of(index, generator) == "random":
        return random_parts.generate_random_part(index, seed)
    return families.generate_part(index, seed, family_names)


def generate(n: int, seed: int = 0, generator: str = DEFAULT_GENERATOR,
             family_names: Sequence[str] | None = None) -> tuple[list[CADProgram], list]:
    """(kept parts, dropped (part, name it repeats)) of parts 0..n-1."""
    check_generator(generator)
    return random_parts.drop_near_duplicates(generate_part(i, seed, generator, family_names) for i in range(n))
