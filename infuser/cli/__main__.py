import sys

from infuser.cli import main

sys.exit(main())
