"""WordNet 3.0 for NLTK's METEOR, offline: laid out from Debian's packages, never downloaded.

NLTK reads WordNet from `<nltk_data>/corpora/wordnet/`: the WordNet 3.0 `dict` files plus a
`lexnames` file. Debian's `wordnet-base` and `wordnet-sense-index` packages install the dict
files in `/usr/share/wordnet/` but not `lexnames` (the list of the 45 lexicographer files,
`lexnames(5WN)`), so `ensure_wordnet()` builds the directory NLTK wants: a copy of every dict
file NLTK opens (NLTK 3.10 refuses symlinks out of its data folder, and hard links), plus a
generated `lexnames`, under

    $DUAL_AEB_NLTK_DATA              when set, else
    <sys.prefix>/nltk_data           (the venv's: `.venv/nltk_data`, on NLTK's default path)

and puts that folder first on `nltk.data.path`. A WordNet NLTK already finds (someone's own
`nltk_data`) is used as it is. `$DUAL_AEB_WORDNET_DIR` names another Debian-style dict folder.

    python -m training.eval.wordnet     # lay it out now and say where it is
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

__all__ = ["DEBIAN_WORDNET_DIR", "INSTALL_HINT", "LEXNAMES", "WordNetStatus", "ensure_wordnet",
           "layout_wordnet", "lexnames_text", "nltk_data_dir", "wordnet_reader"]

DEBIAN_WORDNET_DIR = Path("/usr/share/wordnet")
INSTALL_HINT = ("install WordNet 3.0 from Debian (apt-get install -y wordnet-base "
                "wordnet-sense-index, or `make setup`) and rerun; it is never downloaded")

# lexnames(5WN): file number (the position), lexicographer file name, syntactic category
# (1 noun, 2 verb, 3 adjective, 4 adverb).
LEXNAMES: tuple[tuple[str, int], ...] = (
    ("adj.all", 3), ("adj.pert", 3), ("adv.all", 4), ("noun.Tops", 1), ("noun.act", 1),
    ("noun.animal", 1), ("noun.artifact", 1), ("noun.attribute", 1), ("noun.body", 1),
    ("noun.cognition", 1), ("noun.communication", 1), ("noun.event", 1), ("noun.feeling", 1),
    ("noun.food", 1), ("noun.group", 1), ("noun.location", 1), ("noun.motive", 1),
    ("noun.object", 1), ("noun.person", 1), ("noun.phenomenon", 1), ("noun.plant", 1),
    ("noun.possession", 1), ("noun.process", 1), ("noun.quantity", 1), ("noun.relation", 1),
    ("noun.shape", 1), ("noun.state", 1), ("noun.substance", 1), ("noun.time", 1),
    ("verb.body", 2), ("verb.change", 2), ("verb.cognition", 2), ("verb.communication", 2),
    ("verb.competition", 2), ("verb.consumption", 2), ("verb.contact", 2),
    ("verb.creation", 2), ("verb.emotion", 2), ("verb.motion", 2), ("verb.perception", 2),
    ("verb.possession", 2), ("verb.social", 2), ("verb.stative", 2), ("verb.weather", 2),
    ("adj.ppl", 3),
)

# What NLTK's WordNetCorpusReader opens (its _FILES, lexnames aside); the first ones are
# required, the sense-index files come from wordnet-sense-index.
REQUIRED_FILES = ("data.adj", "data.adv", "data.noun", "data.verb", "index.adj", "index.adv",
                  "index.noun", "index.verb", "adj.exc", "adv.exc", "noun.exc", "verb.exc")
OPTIONAL_FILES = ("index.sense", "cntlist.rev")


def lexnames_text() -> str:
    """The `lexnames` file: `NN<TAB>name<TAB>category` per line, numbered 00-44."""
    return "".join(f"{i:02d}\t{name}\t{cat}\n" for i, (name, cat) in enumerate(LEXNAMES))


def nltk_data_dir() -> Path:
    """The project's own nltk_data folder (see the module docstring)."""
    env = os.environ.get("DUAL_AEB_NLTK_DATA")
    return Path(env) if env else Path(sys.prefix) / "nltk_data"


def _source_dir() -> Path:
    env = os.environ.get("DUAL_AEB_WORDNET_DIR")
    return Path(env) if env else DEBIAN_WORDNET_DIR


def _same(src: Path, dst: Path) -> bool:
    """`dst` is a plain copy of `src` already (same size and mtime)."""
    if dst.is_symlink() or not dst.is_file() or dst.stat().st_nlink > 1:
        return False
    a, b = src.stat(), dst.stat()
    return a.st_size == b.st_size and int(a.st_mtime) == int(b.st_mtime)


def layout_wordnet(root: Path, source: Path) -> Path:
    """Lay out `root/corpora/wordnet/` from the dict files in `source`; returns that folder.

    Copies (about 35 MB): NLTK 3.10 refuses symlinks that lead out of its data folder and
    files with several hard links. Idempotent and safe to run twice at once: each entry is
    made under a temporary name and renamed into place. Raises FileNotFoundError naming the
    first missing required file."""
    missing = [name for name in REQUIRED_FILES if not (source / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{source} lacks the WordNet file {missing[0]}")
    target = root / "corpora" / "wordnet"
    target.mkdir(parents=True, exist_ok=True)
    for name in REQUIRED_FILES + OPTIONAL_FILES:
        src, dst = (source / name).resolve(), target / name
        if not src.is_file() or _same(src, dst):
            continue
        tmp = target / f".{name}.{os.getpid()}.tmp"
        tmp.unlink(missing_ok=True)
        shutil.copy2(src, tmp)
        tmp.chmod(0o644)  # NLTK refuses files others may write
        os.replace(tmp, dst)
    lexnames = target / "lexnames"
    text = lexnames_text()
    if not lexnames.is_file() or lexnames.read_text() != text:
        fd, tmp_name = tempfile.mkstemp(prefix=".lexnames.", dir=target)
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp_name, lexnames)
    return target


@dataclass(frozen=True)
class WordNetStatus:
    """Whether NLTK can read WordNet; `where` the folder, `reason` why not and the fix."""

    available: bool
    where: Path | None = None
    reason: str = ""


def _reader_class():
    from nltk.corpus.reader.wordnet import WordNetCorpusReader

    class WordNet30Reader(WordNetCorpusReader):
        """NLTK's reader, minus its start-up mapping of the "wordnet" corpus onto the loaded
        one (it reads index.sense twice, ~60% of an 8 s load): the loaded one IS WordNet 3.0,
        where NLTK itself skips the mapping. Synsets, lemmas and METEOR are unchanged."""

        def map_wn(self, version: str = "wordnet"):
            return None

    return WordNet30Reader


def _load() -> tuple[object | None, Path | None, str]:
    """The WordNet NLTK finds now as a loaded reader, if it reads a synset, else why not."""
    import nltk
    from nltk.corpus.reader import CorpusReader
    from nltk.corpus.util import LazyCorpusLoader

    try:
        root = nltk.data.find("corpora/wordnet")
        # the multilingual data is never loaded by METEOR; passing NLTK's own lazy loader for
        # it (as nltk.corpus.wordnet does) keeps the reader from warning that it is missing
        omw = LazyCorpusLoader("omw-1.4", CorpusReader, r".*/wn-data-.*\.tab", encoding="utf8")
        reader = _reader_class()(root, omw)
        if not reader.synsets("car"):
            return None, None, f"WordNet under {root} has no synset for 'car'"
    except LookupError:
        return None, None, "NLTK finds no corpora/wordnet"
    except (OSError, AssertionError, ValueError) as exc:
        return None, None, f"{type(exc).__name__}: {exc}"
    return reader, Path(str(root)), ""


def _put_first(nltk, root: Path) -> None:
    if str(root) in nltk.data.path:
        nltk.data.path.remove(str(root))
    nltk.data.path.insert(0, str(root))


_FOUND: tuple[object, WordNetStatus] | None = None


def _ensure() -> tuple[object | None, WordNetStatus]:
    global _FOUND
    if _FOUND is not None:
        return _FOUND
    try:
        import nltk
    except ImportError:
        return None, WordNetStatus(False, None, "nltk is not installed: pip install -e "
                                   "'.[train]'")
    root = nltk_data_dir()
    if (root / "corpora" / "wordnet" / "lexnames").is_file():
        _put_first(nltk, root)
    reader, where, why = _load()
    if reader is None:
        try:
            layout_wordnet(root, _source_dir())
        except FileNotFoundError as exc:
            return None, WordNetStatus(False, None, f"no WordNet ({exc}): {INSTALL_HINT}")
        except OSError as exc:
            return None, WordNetStatus(False, None, f"cannot lay WordNet out under {root} "
                                       f"({exc}): set DUAL_AEB_NLTK_DATA to a writable folder")
        _put_first(nltk, root)
        reader, where, why = _load()
    if reader is None:
        return None, WordNetStatus(False, None, f"NLTK cannot read the WordNet laid out under "
                                   f"{root} ({why}): {INSTALL_HINT}")
    _FOUND = (reader, WordNetStatus(True, where))
    return _FOUND


def ensure_wordnet() -> WordNetStatus:
    """Make WordNet readable by NLTK if it can be (see the module docstring). Cached once found.

    Order: our laid-out folder if it exists, else any WordNet NLTK finds on its own path, else
    lay ours out from the Debian files; unavailable (with the fix) when none of these works."""
    return _ensure()[1]


def wordnet_reader():
    """The loaded WordNet reader for `meteor_score(wordnet=...)`, or None when unavailable."""
    return _ensure()[0]


def main() -> int:
    status = ensure_wordnet()
    if status.available:
        print(f"WordNet for NLTK: {status.where}")
        return 0
    print(f"WordNet unavailable: {status.reason}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
