"""No docstring or comment points at a file that is not in the repository."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: A repository path as the code cites it: a top-level folder, then a file with an extension.
CITED = re.compile(
    r"\b((?:rewardgp|trainers|benchmarks|tests|notebooks|docs)/[\w./-]*\w\.(?:py|ipynb|json|txt|png|md))\b"
)
#: Placeholders that name a family of files, not one file.
TEMPLATE = re.compile(r"[A-Z]{3,}")


def test_every_cited_repository_path_exists():
    missing = []
    for source in [*ROOT.glob("rewardgp/**/*.py"), *ROOT.glob("trainers/*.py"), *ROOT.glob("benchmarks/*.py")]:
        for number, line in enumerate(source.read_text().splitlines(), start=1):
            for cited in CITED.findall(line):
                if TEMPLATE.search(cited):
                    continue
                if not (ROOT / cited).exists():
                    missing.append(f"{source.relative_to(ROOT)}:{number}: {cited}")
    assert not missing, "\n".join(missing)
