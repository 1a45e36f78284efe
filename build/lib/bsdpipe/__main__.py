import sys

from bsdpipe.cli import main

sys.exit(main())
