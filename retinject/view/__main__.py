"""``python -m retinject.view``: the view process (its parameters as JSON on standard input; see ``app``)."""
import sys

from retinject.view.app import main

sys.exit(main())
