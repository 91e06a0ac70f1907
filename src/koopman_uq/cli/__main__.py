import sys

from koopman_uq.cli import main

sys.exit(main())
