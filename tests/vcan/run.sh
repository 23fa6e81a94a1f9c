#!/usr/bin/env bash
# The vcan tier: tandemd, tandem-sim and candump as separate processes on a real kernel's
# SocketCAN (tests/vcan/README.md).
#
#   tests/vcan/run.sh [RUN...]        runs: term to_bus fault kill mode_single mode_preload (default all)
#
# Where the host kernel has vcan, the scenarios run here (as root). Otherwise a VM boots under
# qemu/TCG from an initramfs holding busybox, the CAN modules, candump/cansend and statically
# linked builds of the binaries. Prints one `vcan: PASS|FAIL ...` line per check and, last,
# `vcan: N passed, M failed`. Exit status 0 only if every check passed; a VM that cannot start
# is a failure, never a skip.
#
# The Python peers (tests/vcan/peers/) run in a virtualenv, $OUT/venv, made here from the pins in
# tests/vcan/requirements.txt (and made again when they change). The VM sees the host's root
# read-only over virtio-9p at /host and runs that venv's python in a chroot of it
# (tests/vcan/README.md, "Python in the VM").
#
# Environment: TANDEM_VCAN_MODE=auto|host|vm (default auto), TANDEM_VCAN_TIMEOUT (VM seconds,
# default 1800), CARGO_TARGET_DIR for the static build (default target/vcan), TANDEM_VCAN_EDS_DIR
# (EDS files for the canopen_eds run to check instead of config/eds).
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
OUT="${TANDEM_VCAN_OUT:-$ROOT/target/vcan}"
MODE="${TANDEM_VCAN_MODE:-auto}"
TIMEOUT="${TANDEM_VCAN_TIMEOUT:-1800}"
TARGET=x86_64-unknown-linux-gnu
BINS=(tandemd tandemctl tandem-sim tandem-replay tandem-vcan)
VENV="$OUT/venv"
REQUIREMENTS="$HERE/requirements.txt"

fail() {
  # The tier's own verdict line, so CI shows a failure even when nothing ran.
  echo "vcan: FAIL harness: $*"
  echo "vcan: 0 passed, 1 failed"
  exit 1
}

host_has_vcan() {
  command -v ip >/dev/null 2>&1 || return 1
  if ip link show vcan0 >/dev/null 2>&1; then
    ip -details link show vcan0 2>/dev/null | grep -q vcan
    return
  fi
  ip link add dev vcan0 type vcan 2>/dev/null && ip link set vcan0 up
}

# Statically linked release builds (a separate target dir: the normal cache is untouched).
build() {
  echo "vcan-harness: building ${BINS[*]} statically into $OUT" >&2
  local t0=$SECONDS
  (cd "$ROOT" && CARGO_TARGET_DIR="$OUT" CARGO_PROFILE_RELEASE_DEBUG=0 \
    RUSTFLAGS="-C target-feature=+crt-static" \
    cargo build --release --locked --quiet --target "$TARGET" \
      -p tandem-daemon --bin tandemd --bin tandem-replay -p tandem-ctl --bin tandemctl -p tandem-sim --bin tandem-sim \
      -p tandem-tests --bin tandem-vcan) >&2 || fail "the static build failed"
  BIN_DIR="$OUT/$TARGET/release"
  for b in "${BINS[@]}"; do
    [ -x "$BIN_DIR/$b" ] || fail "$BIN_DIR/$b was not built"
  done
  echo "vcan-harness: built in $((SECONDS - t0)) s" >&2
}

# The peers' virtualenv from the pinned requirements, made again only when they changed (the
# copy of the file inside the venv says which pins it holds). Every package is pinned, so
# --no-deps installs exactly that set and `pip check` proves it complete.
make_venv() {
  local stamp="$VENV/requirements.txt" py t0=$SECONDS
  # The stamp alone is not enough: a venv moved with its target directory keeps its stamp and
  # may no longer run; it must still import the peers' packages.
  if [ -x "$VENV/bin/python" ] && cmp -s "$REQUIREMENTS" "$stamp" && "$VENV/bin/python" -c 'import canopen, can' 2>/dev/null; then
    return
  fi
  # The interpreter itself, not a wrapper such as pyenv's shim, so that the venv works in the
  # VM's chroot of the host too.
  py=$(python3 -c 'import sys; print(sys.executable)' 2>/dev/null) || fail "no python3 for the peers' venv"
  echo "vcan-harness: making the peers' venv $VENV from $REQUIREMENTS ($py)" >&2
  rm -rf "$VENV"
  "$py" -m venv "$VENV" >&2 || fail "$py -m venv $VENV failed (apt-get install python3-venv)"
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps -r "$REQUIREMENTS" >&2 ||
    fail "pip install -r $REQUIREMENTS failed"
  "$VENV/bin/python" -m pip check --disable-pip-version-check >&2 || fail "the venv's packages are incomplete (pip check)"
  "$VENV/bin/python" -c 'import canopen, can' >&2 || fail "the venv cannot import canopen and can"
  cp "$REQUIREMENTS" "$stamp"
  echo "vcan-harness: venv made in $((SECONDS - t0)) s" >&2
}

run_host() {
  for t in candump cansend canplayer; do
    command -v "$t" >/dev/null 2>&1 || fail "$t is missing (apt-get install can-utils)"
  done
  # The robot run's second bus.
  if ! ip link show vcan1 >/dev/null 2>&1; then
    { ip link add dev vcan1 type vcan && ip link set vcan1 up; } || fail "cannot create vcan1 (the robot run's second bus)"
  fi
  build
  make_venv
  # The peers run the venv's python directly here; TANDEM_VCAN_SRC is the checkout as that
  # python sees it (the scripts and the EDS files).
  export TANDEM_VCAN_PYTHON="$VENV/bin/python" TANDEM_VCAN_SRC="$ROOT"
  local status=0
  "$BIN_DIR/tandem-vcan" scenarios --bin-dir "$BIN_DIR" --config "$HERE/vcan0.toml" --work /tmp/vcan "$@" || status=$?
  exit "$status"
}

# ---- the VM ----

need_packages() {
  local missing=()
  command -v qemu-system-x86_64 >/dev/null 2>&1 || missing+=(qemu-system-x86)
  compgen -G "/boot/vmlinuz-*" >/dev/null || missing+=(linux-image-amd64)
  [ -x /bin/busybox ] && file -L /bin/busybox 2>/dev/null | grep -q "statically linked" || missing+=(busybox-static)
  command -v candump >/dev/null 2>&1 && command -v cansend >/dev/null 2>&1 && command -v canplayer >/dev/null 2>&1 ||
    missing+=(can-utils)
  command -v cpio >/dev/null 2>&1 || missing+=(cpio)
  command -v file >/dev/null 2>&1 || missing+=(file)
  command -v modprobe >/dev/null 2>&1 || missing+=(kmod)
  python3 -m venv --help >/dev/null 2>&1 || missing+=(python3 python3-venv)
  if [ ${#missing[@]} -gt 0 ]; then
    [ "$(id -u)" = 0 ] || fail "missing packages ${missing[*]} and not root to install them"
    echo "vcan-harness: installing ${missing[*]}" >&2
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      "${missing[@]}") >&2 || fail "apt-get install ${missing[*]} failed"
  fi
}

# The newest kernel that has both a vmlinuz and its modules.
pick_kernel() {
  local v
  for v in $(ls /boot/vmlinuz-* 2>/dev/null | sed 's|/boot/vmlinuz-||' | sort -V -r); do
    if [ -d "/lib/modules/$v" ] && [ -r "/boot/vmlinuz-$v" ]; then
      echo "$v"
      return
    fi
  done
  return 1
}

# Copies a module into the initramfs, decompressed (busybox insmod takes plain .ko).
add_module() {
  local kver=$1 name=$2 dest=$3 path
  path=$(modinfo -k "$kver" -n "$name" 2>/dev/null) || fail "kernel $kver has no module $name"
  case "$path" in
    *.ko) cp "$path" "$dest/$name.ko" ;;
    *.ko.xz) xz -dc "$path" >"$dest/$name.ko" ;;
    *.ko.zst) zstd -qdc "$path" >"$dest/$name.ko" ;;
    *.ko.gz) gzip -dc "$path" >"$dest/$name.ko" ;;
    *) fail "unexpected module file $path" ;;
  esac
}

# A dynamically linked program and the shared libraries it needs, loader included.
add_program() {
  local prog=$1 root=$2 lib
  cp "$prog" "$root/bin/"
  if ! file -L "$prog" | grep -q "statically linked"; then
    for lib in $(ldd "$prog" | grep -o '/[^ ]*'); do
      mkdir -p "$root$(dirname "$lib")"
      cp -L "$lib" "$root$lib"
    done
  fi
}

# The modules that mount the host's root over virtio-9p, dependencies first, as modprobe orders
# them for kernel $1 (virtio and virtio_pci are modules in Debian's kernel; a kernel with some
# built in lists fewer).
ninep_modules() {
  local m
  for m in 9pnet_virtio virtio_pci 9p; do modprobe -S "$1" --show-depends "$m" 2>/dev/null; done |
    awk '$1 == "insmod" { print $2 }' | sed 's|.*/||; s|\.ko.*$||' | awk '!seen[$0]++'
}

pack_initramfs() {
  local kver=$1 root="$OUT/initramfs" m
  shift
  rm -rf "$root"
  mkdir -p "$root"/{bin,dev,proc,sys,tmp,etc,lib/modules}
  cp /bin/busybox "$root/bin/busybox"
  for b in "${BINS[@]}"; do cp "$BIN_DIR/$b" "$root/bin/"; done
  add_program "$(command -v candump)" "$root"
  add_program "$(command -v cansend)" "$root"
  add_program "$(command -v canplayer)" "$root"
  # busybox-static has no chrt; util-linux's needs only libc.
  add_program "$(command -v chrt)" "$root"
  # can-dev before vcan (vcan depends on it), can before can-raw and can-bcm (the broadcast
  # manager: python-can's periodic sends, as the peers' SYNC and heartbeat).
  for m in can can-dev can-raw can-bcm vcan; do add_module "$kver" "$m" "$root/lib/modules"; done
  # virtio-9p for the host's root (below, "-virtfs"): init loads them in this order.
  local ninep
  ninep=$(ninep_modules "$kver")
  for m in 9p 9pnet 9pnet_virtio; do
    grep -qx "$m" <<<"$ninep" || fail "modprobe -S $kver --show-depends lists no $m (virtio-9p for the peers' python)"
  done
  for m in $ninep; do add_module "$kver" "$m" "$root/lib/modules"; done
  printf '%s\n' $ninep >"$root/etc/vcan-9p-modules"
  # The peers' python: the venv's, in a chroot of the host's root, which init mounts at /host.
  # The venv and the checkout have the same paths there as here.
  printf '#!/bin/sh\nexec chroot /host %s "$@"\n' "$VENV/bin/python" >"$root/bin/vcan-python"
  chmod 755 "$root/bin/vcan-python"
  printf 'TANDEM_VCAN_PYTHON=/bin/vcan-python\nTANDEM_VCAN_SRC=%s\n' "$ROOT" >"$root/etc/vcan-python.env"
  # canopen_eds checks these EDS files (a host path) instead of config/eds against the devices.
  if [ -n "${TANDEM_VCAN_EDS_DIR:-}" ]; then
    printf 'export TANDEM_VCAN_EDS_DIR=%s\n' "$(cd "$TANDEM_VCAN_EDS_DIR" && pwd)" >>"$root/etc/vcan-python.env"
  fi
  cp "$HERE/vcan0.toml" "$root/etc/vcan0.toml"
  cp "${TANDEM_VCAN_INIT:-$HERE/init}" "$root/init"
  chmod 755 "$root/init"
  printf '%s\n' "$*" >"$root/etc/vcan-runs"
  (cd "$root" && find . | cpio -o -H newc --quiet) >"$OUT/initramfs.cpio" || fail "cpio failed"
}

run_vm() {
  # The VM runs the peers' python in a chroot of the host's root with a tmpfs of its own on
  # /tmp (init), so a checkout or venv under /tmp is invisible there: every Python run would
  # fail with "chroot: can't execute". Said once, here.
  case "$ROOT/" in
    /tmp/*) fail "the checkout $ROOT is under /tmp, which the VM's chroot of the host cannot see (it mounts its own /tmp); clone it elsewhere" ;;
  esac
  case "$VENV/" in
    /tmp/*) fail "the peers' venv $VENV is under /tmp, which the VM's chroot of the host cannot see; set TANDEM_VCAN_OUT elsewhere" ;;
  esac
  need_packages
  build
  make_venv
  local kver
  kver=$(pick_kernel) || fail "no kernel in /boot with modules in /lib/modules (install linux-image-amd64)"
  pack_initramfs "$kver" "$@"
  local console="$OUT/console.log" t0=$SECONDS status=0
  echo "vcan-harness: booting kernel $kver under qemu/TCG (timeout ${TIMEOUT} s)" >&2
  # -smp 1: with two vCPUs a 1 kHz sleep loop woke up to ~100 ms late (DESIGN.md).
  # -m 2048: candump's 256 MiB receive buffer may fill while it lags behind the bus.
  # -virtfs: the host's root, read-only, for the peers' python (init mounts it at /host);
  # multidevs=remap keeps inode numbers unique across the host's mounts under /.
  timeout --kill-after=10 "$TIMEOUT" qemu-system-x86_64 -accel tcg -smp 1 -m 2048 -nographic -no-reboot \
    -virtfs local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap \
    -kernel "/boot/vmlinuz-$kver" -initrd "$OUT/initramfs.cpio" \
    -append "console=ttyS0 quiet loglevel=3 panic=-1 rdinit=/init" \
    </dev/null >"$console" 2>&1 || status=$?
  tr -d '\r' <"$console" >"$console.txt"
  echo "vcan-harness: VM ran $((SECONDS - t0)) s (qemu status $status), console in $console.txt" >&2
  grep '^vcan' "$console.txt" | grep -v '^vcan: [0-9]* passed, [0-9]* failed$' || true
  local verdict
  verdict=$(grep -E '^vcan: [0-9]+ passed, [0-9]+ failed$' "$console.txt" | tail -n 1 || true)
  if [ -z "$verdict" ]; then
    echo "vcan-harness: last console lines:" >&2
    tail -n 30 "$console.txt" >&2
    [ "$status" = 124 ] && fail "the VM timed out after ${TIMEOUT} s"
    fail "the VM did not report a result (qemu status $status)"
  fi
  echo "$verdict"
  grep -q '^vcan-exit: 0$' "$console.txt" || exit 1
  # init's own FAIL lines (a module that did not load, a mount that failed) are outside the count.
  grep -q '^vcan: FAIL vm' "$console.txt" && exit 1
  case "$verdict" in
    "vcan: 0 passed,"*) exit 1 ;;
    *", 0 failed") exit 0 ;;
    *) exit 1 ;;
  esac
}

case "$MODE" in
  host) run_host "$@" ;;
  vm) run_vm "$@" ;;
  auto)
    if host_has_vcan; then
      echo "vcan-harness: the host has vcan0: running the scenarios here" >&2
      run_host "$@"
    else
      echo "vcan-harness: no vcan on this host: booting a VM" >&2
      run_vm "$@"
    fi
    ;;
  *) fail "TANDEM_VCAN_MODE must be auto, host or vm" ;;
esac
