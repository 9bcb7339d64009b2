"""hloc pairs lists: one "name0 name1" per line, image names relative to the image root."""
from pathlib import Path

from . import atomic_write


def parse_pairs(path):
    """Read a pairs file into a list of (name0, name1), in file order; blank lines are skipped."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Pairs file {path} does not exist.")
    pairs = []
    for line_number, line in enumerate(path.read_text().splitlines(), 1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 2:
            raise ValueError(
                f"{path}:{line_number}: expected two image names separated by whitespace, got {line!r}")
        pairs.append((tokens[0], tokens[1]))
    return pairs


def parse_retrieval(path):
    """Pairs as hloc's parse_retrieval returns them: dict name0 -> list of name1 (file order)."""
    retrieval = {}
    for name0, name1 in parse_pairs(path):
        retrieval.setdefault(name0, []).append(name1)
    return retrieval


def unwritable_names(names):
    """The names a pairs file cannot hold: empty ones, and those with whitespace, its separator."""
    return [name for name in names if not name or any(c.isspace() for c in name)]


def write_pairs(path, pairs):
    """Write (name0, name1) pairs, one per line with a single trailing newline (what all hloc readers accept)."""
    lines = []
    for name0, name1 in pairs:
        unwritable = unwritable_names((name0, name1))
        if unwritable:
            raise ValueError(f"Image name {unwritable[0]!r} in pair ({name0!r}, {name1!r}) is empty or has "
                             "whitespace.")
        lines.append(f"{name0} {name1}")
    with atomic_write(path) as tmp:
        tmp.write_text("".join(line + "\n" for line in lines))
    return Path(path)


def unique_unordered(pairs):
    """Drop repeated and reversed duplicates and self-pairs, keeping the first orientation seen."""
    seen, unique = set(), []
    for name0, name1 in pairs:
        key = frozenset((name0, name1))
        if name0 == name1 or key in seen:
            continue
        seen.add(key)
        unique.append((name0, name1))
    return unique
