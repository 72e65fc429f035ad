import sys

from ntp_lite.cli import console

sys.exit(console())
