"""`python -m imap_jax train|sweep [KEY=value ...]`; see `imap_jax/cli.py`."""
import sys

from imap_jax.cli import main

sys.exit(main())
