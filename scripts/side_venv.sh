# Sourced by the setup scripts that build a venv beside the project's own (.venv-devkit, .venv-llamacpp).
# `side_venv DIR MODULE`: when DIR's Python already imports MODULE the calling script exits at once (a
# rerun costs nothing); otherwise DIR is created if missing and pip is upgraded in it. `quiet CMD...`
# runs CMD without the warnings about this machine's absent local pip index folders.
quiet() { "$@" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2); }

side_venv() {
  local dir=$1 module=$2
  if [ -x "$dir/bin/python" ] && "$dir/bin/python" -c "import $module" 2>/dev/null; then
    exit 0
  fi
  local py=${PYTHON:-python3.11}
  command -v "$py" >/dev/null || py=python3
  [ -x "$dir/bin/python" ] || "$py" -m venv "$dir"
  quiet "$dir/bin/pip" install -q --upgrade pip
}
