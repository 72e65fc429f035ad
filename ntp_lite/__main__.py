import sys

from ntp_lite.cli import main

sys.exit(main())
