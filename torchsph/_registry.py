"""One registry type for every pluggable piece (kernels, forces, scenes, source terms, data
families and formats): lookup by name with an error that lists the valid names, and a
decorator that refuses to register a name twice."""

from __future__ import annotations

from typing import Callable, TypeVar

from ._checks import check_choice

T = TypeVar("T")


class Registry(dict):
    """A ``name -> entry`` dict of one kind of thing (``kind`` names it in error messages)."""

    def __init__(self, kind: str):
        super().__init__()
        self.kind = kind

    def add(self, name: str, entry: T) -> T:
        """Register ``entry`` under ``name``; a name already taken is an error."""
        if name in self:
            raise ValueError(f"{self.kind} {name!r} is already registered; pick another name")
        self[name] = entry
        return entry

    def register(self, name: str) -> Callable[[T], T]:
        """Class or function decorator: register under ``name`` (classes also get ``.name``)."""

        def deco(obj):
            self.add(name, obj)
            if isinstance(obj, type):
                obj.name = name
            return obj

        return deco

    def lookup(self, name: str):
        """The entry ``name`` (a name that differs only in case is taken: ``"di"`` is ``"DI"``);
        an unknown name is an error listing the valid ones."""
        return self[self.canonical(name)]

    def canonical(self, name: str) -> str:
        """The registered spelling of ``name``, which may differ from it only in case."""
        if isinstance(name, str) and name not in self:
            same = [k for k in self if isinstance(k, str) and k.lower() == name.lower()]
            if len(same) == 1:
                return same[0]
        check_choice(self.kind, name, self)
        return name
