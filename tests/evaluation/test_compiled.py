import math
import subprocess
import sys


def test_kernels_run_where_numba_cannot_write_a_cache():
    # a read-only install without a writable home: numba finds no cache directory (simulated by
    # refusing every one); the kernels must still import and run, compiled in the process
    code = (
        "import numba.core.caching as caching\n"
        "def refuse(locator):\n"
        "    raise PermissionError('read-only file system')\n"
        "caching._CacheLocator.ensure_cache_path = refuse\n"
        "import numpy as np\n"
        "from handuq.evaluation.pose import point_errors\n"
        "print(point_errors(np.zeros((2, 3)), np.ones((2, 3))).tolist())\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == str([math.sqrt(3.0)] * 2)
