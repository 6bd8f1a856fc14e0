"""A vector laid out as named blocks: the one place its offsets are computed.

The VDC step's state ``c``, its log and its gain vector ``g`` are each a :class:`Layout`
(:func:`eha_design.numeric.vdc_step.vdc_layouts`); the builder, the initial state, the
controller's names, the export and the tests read offsets from it instead of adding sizes
by hand. A layout is plain data (no SymPy, no CasADi): the on-disk cache stores it as
:meth:`Layout.to_json` and a cache hit rebuilds it with :meth:`Layout.from_json`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence


class Layout:
    """An ordered list of named blocks, each a tuple of element names.

    ``Layout([("theta_hat", ["m_e_hat", "C_h_hat"]), ("u_prev", ["u_prev"])])``:
    :meth:`slice` of a block, :meth:`index` of an element, :attr:`names` (all elements in
    order), :attr:`size`. Block names and element names are each unique.
    """

    def __init__(self, blocks: Iterable[tuple[str, Sequence[str]]]):
        self.blocks: tuple[tuple[str, tuple[str, ...]], ...] = tuple((str(b), tuple(map(str, e))) for b, e in blocks)
        self._slices: dict[str, slice] = {}
        start = 0
        for block, elems in self.blocks:
            if block in self._slices:
                raise ValueError(f"layout: block {block!r} appears twice")
            self._slices[block] = slice(start, start + len(elems))
            start += len(elems)
        self.names: tuple[str, ...] = tuple(n for _, elems in self.blocks for n in elems)
        self._index = {n: k for k, n in enumerate(self.names)}
        if len(self._index) != len(self.names):
            dup = sorted({n for n in self.names if self.names.count(n) > 1})
            raise ValueError(f"layout: element names {dup} appear twice")

    @property
    def size(self) -> int:
        return len(self.names)

    def slice(self, block: str) -> slice:
        """The elements of ``block``: ``vector[layout.slice("theta_hat")]``."""
        try:
            return self._slices[block]
        except KeyError:
            raise KeyError(f"layout has no block {block!r}; blocks: {', '.join(self._slices)}") from None

    def index(self, name: str) -> int:
        """The position of element ``name`` in the vector."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"layout has no element {name!r}") from None

    def block_names(self, block: str) -> tuple[str, ...]:
        """The element names of ``block``."""
        return self.names[self.slice(block)]

    def extended(self, block: str, names: Sequence[str]) -> "Layout":
        """This layout with ``block`` appended (a wrapper that adds states, gains or logs)."""
        return Layout(self.blocks + ((block, tuple(names)),))

    def to_json(self) -> list:
        """``[[block, [element, ...]], ...]``, what :meth:`from_json` reads."""
        return [[b, list(e)] for b, e in self.blocks]

    @classmethod
    def from_json(cls, data: Sequence) -> "Layout":
        return cls((b, e) for b, e in data)

    def __eq__(self, other) -> bool:
        return isinstance(other, Layout) and self.blocks == other.blocks

    def __hash__(self) -> int:
        return hash(self.blocks)

    def __repr__(self) -> str:
        return "Layout(" + ", ".join(f"{b}[{len(e)}]" for b, e in self.blocks) + ")"
