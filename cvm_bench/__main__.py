import sys

from cvm_bench.commands import main

sys.exit(main())
