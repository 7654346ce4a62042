"""``python -m agent_runtime.cli``: how the launcher starts its children."""
import sys

from agent_runtime.cli import main

sys.exit(main())
