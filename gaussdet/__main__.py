import sys

from gaussdet.cli import main

sys.exit(main())
