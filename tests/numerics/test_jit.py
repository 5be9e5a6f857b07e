"""How the package compiles: whether numba's cache holds a kernel, as numba itself decides it."""

import subprocess
import sys
import textwrap


def test_is_cached_follows_numbas_own_cache(tmp_path):
    """False before the first call on an empty cache, True once compiled (in that process and in
    the next), False again when the source changes (numba's index is of the old source)."""
    module = tmp_path / "kern.py"
    module.write_text("from numba import njit\n\n@njit(cache=True)\ndef twice(x):\n    return 2 * x\n")
    script = textwrap.dedent(
        """
        import sys
        sys.path.insert(0, sys.argv[1])
        from rehab_ilc.numerics.jit import is_cached
        import kern
        before = is_cached(kern.twice)
        kern.twice(1.0)
        print(before, is_cached(kern.twice))
        """
    )
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PATH": "/usr/bin:/bin"}

    def run():
        done = subprocess.run([sys.executable, "-c", script, str(tmp_path)], env=env, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        return done.stdout.split()

    assert run() == ["False", "True"]
    assert run() == ["True", "True"]
    module.write_text(module.read_text().replace("2 * x", "3 * x") + "\n")
    assert run() == ["False", "True"]


def test_is_cached_is_false_for_what_it_cannot_tell():
    from rehab_ilc.numerics.jit import is_cached

    assert is_cached(object()) is False
