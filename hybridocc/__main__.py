import sys

from hybridocc.cli import main

sys.exit(main())
