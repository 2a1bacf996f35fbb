"""`python -m selfdreamer.deploy.dashboard ...`: see server.py."""
import sys

from .server import main

sys.exit(main())
