# Sourced by build.sh and fuzz.sh: a compiler cache outside the clone, reused by every clone and
# CI run on the machine (never depended on: without ccache, or with INSMOS_CCACHE=0, builds run
# as before, and a cold cache costs only its first build). Paths are hashed relative to the clone
# (CCACHE_BASEDIR), so another clone of the same commit hits the same entries.
# Sets `compiler_launcher` to the CMake arguments to pass (empty without ccache).
compiler_launcher=()
if [ "${INSMOS_CCACHE:-1}" = 1 ] && command -v ccache > /dev/null; then
  export CCACHE_BASEDIR=$repo
  export CCACHE_DIR=${CCACHE_DIR:-${INSMOS_CACHE:-$HOME/.cache/insmos}/ccache}
  compiler_launcher=(-DCMAKE_C_COMPILER_LAUNCHER=ccache -DCMAKE_CXX_COMPILER_LAUNCHER=ccache)
fi
