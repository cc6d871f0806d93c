import sys

from turbojet.cli import main

sys.exit(main())
