"""Design-model files written by hand for tests: the text of an ASCII PLY mesh."""

from __future__ import annotations

from collections.abc import Iterable, Sequence


def ascii_ply_mesh(
    vertices: Iterable[Sequence[float]], faces: Iterable[Sequence[int]], index_type: str = "int"
) -> str:
    """An ASCII PLY mesh: float64 vertices (printed exactly) and polygon faces."""
    vertices, faces = list(vertices), list(faces)
    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(vertices)}",
        "property double x",
        "property double y",
        "property double z",
        f"element face {len(faces)}",
        f"property list uchar {index_type} vertex_indices",
        "end_header",
    ]
    lines += [" ".join(repr(float(c)) for c in vertex) for vertex in vertices]
    lines += [" ".join(str(int(i)) for i in [len(face), *face]) for face in faces]
    return "\n".join(lines) + "\n"
