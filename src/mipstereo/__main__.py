import sys

from mipstereo.cli import main

sys.exit(main())
