"""Write docs/case-keys.md from studsim/defaults.toml (``python docs/make_case_keys.py``)."""
from pathlib import Path

from studsim.config import keys_markdown

if __name__ == "__main__":
    path = Path(__file__).with_name("case-keys.md")
    path.write_text(keys_markdown())
    print(path)
