"""Every "DESIGN §N" in the tree points at a section of docs/DESIGN.md."""
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_design_reference_has_its_section():
    design = (ROOT / "docs/DESIGN.md").read_text()
    sections = set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", design, re.M))
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    missing = []
    for name in files:
        path = ROOT / name
        if path.suffix not in {".py", ".cpp", ".hpp", ".md", ".cfg", ".yaml", ".json", ".def", ".sh"} or not path.is_file():
            continue
        for n in re.findall(r"DESIGN(?:\.md)? §(\d+(?:\.\d+)?)", path.read_text(errors="replace")):
            if n not in sections:
                missing.append(f"{name}: DESIGN §{n}")
    assert not missing, missing
    assert {"2", "3.1", "3.2", "3.3", "5", "6", "7", "8", "10"} <= sections
