"""kneeprep's exception types. Every message names the file, key or element at fault."""


class KneeprepError(ValueError):
    """Bad input or a failed stage; the message says what and where."""


class SpecimenError(KneeprepError):
    """specimen.yaml is invalid; holds one line per problem."""

    def __init__(self, path, problems: list[str]):
        self.path = str(path)
        self.problems = list(problems)
        super().__init__(f"{path}: {len(problems)} problem(s):\n" + "\n".join(f"  {p}" for p in problems))


class ImageError(KneeprepError):
    """An image could not be read or is unusable."""


class MeshError(KneeprepError):
    """A surface or volume mesh is unusable."""


class DeckError(KneeprepError):
    """A deck (native or Abaqus) is invalid."""


class SolverError(KneeprepError):
    """The solver stopped (instability, NaN, bad input)."""
