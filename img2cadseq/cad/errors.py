"""Typed errors for CAD input and compilation; each message is one line, fit for a CLI."""


class CADError(Exception):
    """Base class: the input cannot become a valid solid. str(e) is a one-line reason."""


class InvalidInputError(CADError):
    """A file that is not a readable program (bad JSON, unknown entity, missing field)."""


class EmptyProfileError(CADError):
    """An extrude feature that names no profile (a known DeepCAD quirk)."""

    def __init__(self, feature: str):
        super().__init__(f"extrude feature '{feature}' has no profiles")
        self.feature = feature

    def __reduce__(self):  # pickled across processes (Ray tasks, pools): rebuilt from the feature, not the message
        return type(self), (self.feature,)


class UnsupportedFeatureError(CADError):
    """A construct the program model does not carry."""


class InvalidProgramError(CADError):
    """A program that is well-formed but geometrically bad (see the subclasses)."""


class DegenerateCurveError(InvalidProgramError):
    pass


class OpenLoopError(InvalidProgramError):
    pass


class ZeroExtentError(InvalidProgramError):
    pass


class SelfIntersectionError(InvalidProgramError):
    pass


class EmptyResultError(InvalidProgramError):
    pass


class KernelError(CADError):
    """OpenCascade failed on an input that passed the program checks."""
