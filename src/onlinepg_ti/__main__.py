"""`python -m onlinepg_ti` = the onlinepg-ti CLI."""
import sys

from .cli import main

sys.exit(main())
