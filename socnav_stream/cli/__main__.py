import sys

from socnav_stream.cli import main

sys.exit(main())
