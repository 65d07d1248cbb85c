"""``python -m studies``: the study commands, each with its line and its command."""

from studies.catalog import listing

print(listing())
