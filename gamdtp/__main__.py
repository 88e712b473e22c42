import sys

from gamdtp.cli import main

sys.exit(main())
