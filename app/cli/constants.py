"""Names and exit codes of the command line."""

PROG = "buildscan"
COMMANDS = (
    "info",
    "preprocess",
    "planes",
    "compare",
    "generate",
    "distance",
    "bench-registration",
    "register",
    "curtainwall",
    "make-facade",
    "denoise",
    "quality",
    "make-scenes",
    "classify",
    "train",
    "import",
    "tiles",
    "changes",
    "progress",
    "generate-epochs",
)

EXIT_OK = 0
EXIT_UNEXPECTED = 1
EXIT_USAGE = 2
