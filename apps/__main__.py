import sys

from apps.cli import main

if __name__ == "__main__":  # not in the processes distributed.launch spawns
    sys.exit(main())
