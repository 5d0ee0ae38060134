#!/usr/bin/env bash
# Build the vcan VM's guest images (called by .ci/vcan-vm; not meant to be run on its own).
#
# Why three pieces instead of one image: they change at different rates and cost very different
# amounts to rebuild.
#   base-<key>.sqfs     the guest's userland: busybox, iproute2 (ip, tc), can-utils, the glibc
#                       libraries they and Python need, the interpreter the venv points to and the
#                       venv itself, all at their host paths (the venv and its editable install
#                       hold absolute paths). ~1 GB, about a minute to build; keyed by the kernel,
#                       the Debian packages, the interpreter and the venv's contents.
#   project-<key>.sqfs  the checkout's files (tracked and untracked-not-ignored: the working tree
#                       that is being tested) with compiled bytecode; seconds to build, keyed by a
#                       hash of every file's content.
#   initramfs           busybox, the kernel modules and /init; rebuilt on every run (about 1 s).
# The guest reads both images over virtio-blk (fast; 9p of the host's root took 85 s just to
# import the stack's packages) and stacks them under a tmpfs overlay, so every path is writable.
# Images are uncompressed squashfs: decompression would be emulated under TCG.
#
# A key is the sha256 of a manifest listing everything that goes in; the manifest is kept next to
# the image, so a rebuild can say what changed. An image whose key does not match is rebuilt,
# never reused.
#
# Usage: build-guest.sh CACHE_DIR CHECKOUT VENV KERNEL_VERSION OUT_ENV_FILE
set -euo pipefail

cache=$1 checkout=$2 venv=$3 kver=$4 env_out=$5
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$cache"
log() { echo "vcan-vm: $*" >&2; }

py_home=$(sed -n 's/^home *= *//p' "$venv/pyvenv.cfg")        # .../bin of the base interpreter
py_prefix=$(dirname "$py_home")
py_exe=$(readlink -f "$venv/bin/python")
py_ver=$("$venv/bin/python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
[ -x "$py_exe" ] || { echo "vcan-vm: error: the venv's interpreter $py_exe is missing (rebuild $venv)" >&2; exit 1; }

# Host programs the guest gets, with their shared libraries (busybox is static).
host_tools=(/usr/sbin/ip /usr/sbin/tc /usr/bin/candump /usr/bin/cansend /usr/bin/cangen
            /usr/bin/cansequence /usr/bin/canbusload /sbin/ldconfig /usr/bin/nice)
debs=(linux-image-"$kver" busybox-static can-utils iproute2 libc6 qemu-system-x86)

# ---- keys -----------------------------------------------------------------------------------
# Contents of a tree as "path size mtime" lines: cheap for ~20k files and changes whenever pip
# installs, upgrades or removes anything. Bytecode is left out (it is regenerated in the image).
tree_sig() { find "$1" \( -name __pycache__ -prune \) -o -type f -printf '%P %s %T@\n' -o -type l -printf '%P -> %l\n' | LC_ALL=C sort; }

base_manifest=$(mktemp)
project_manifest=$(mktemp)
trap 'rm -f "$base_manifest" "$project_manifest"' EXIT
{
  echo "builder $(sha256sum "$here/build-guest.sh" | cut -d' ' -f1)"
  echo "kernel $kver $(sha256sum "/boot/vmlinuz-$kver" | cut -d' ' -f1)"
  dpkg-query -W -f='deb ${Package} ${Version}\n' "${debs[@]}" 2>/dev/null | LC_ALL=C sort
  echo "venv $venv"
  echo "python $py_exe $py_ver $(sha256sum "$py_exe" | cut -d' ' -f1)"
  echo "== interpreter tree $py_prefix"; tree_sig "$py_prefix/lib/python$py_ver" | grep -v -E '^(test|site-packages)/' | sha256sum
  echo "== venv tree"; tree_sig "$venv" | sha256sum
} > "$base_manifest"
base_key=$(sha256sum "$base_manifest" | cut -c1-16)

cd "$checkout"
mapfile -d '' project_files < <(git ls-files -z -co --exclude-standard | while IFS= read -r -d '' f; do [ -f "$f" ] && printf '%s\0' "$f"; done)
{
  echo "builder $(sha256sum "$here/build-guest.sh" | cut -d' ' -f1)"
  echo "checkout $checkout"
  printf '%s\0' "${project_files[@]}" | xargs -0 sha256sum
} > "$project_manifest"
project_key=$(sha256sum "$project_manifest" | cut -c1-16)

# ---- helpers --------------------------------------------------------------------------------
# The shared libraries (outside the copied trees) that ELF files need, as absolute paths.
lib_closure() {
  xargs -0 -r ldd 2>/dev/null | awk '/=> \//{print $3} /^\t\/[^ ]+ \(/{print $1}' | LC_ALL=C sort -u
}

# Report why a cached image is not reused (the previous manifest against the new one).
explain_rebuild() {  # name manifest
  local old
  old=$(ls -t "$cache/$1"-*.manifest 2>/dev/null | head -1 || true)
  if [ -n "$old" ]; then
    log "$1 image is stale (key changed), rebuilding; what changed:"
    diff "$old" "$2" | grep '^[<>]' | head -8 | sed 's/^/    /' >&2 || true
  else
    log "$1 image: none cached, building"
  fi
}

# Copy absolute paths into a staging root, keeping their paths (symlinks resolved for files).
stage_paths() {  # root path...
  local root=$1; shift
  local p
  for p in "$@"; do
    mkdir -p "$root$(dirname "$p")"
    cp -L --preserve=mode,timestamps "$p" "$root$p"
  done
}

mksq() {  # staging output
  mksquashfs "$1" "$2.tmp" -noI -noD -noF -noX -no-xattrs -all-root -quiet -no-progress >/dev/null
  mv -f "$2.tmp" "$2"
}

# ---- base image -----------------------------------------------------------------------------
base_img="$cache/base-$base_key.sqfs"
if [ -f "$base_img" ] && cmp -s "$base_manifest" "$cache/base-$base_key.manifest"; then
  log "base image: cached ($base_key)"
else
  explain_rebuild base "$base_manifest"
  t0=$(date +%s)
  stage=$(mktemp -d "$cache/stage-base.XXXXXX")
  # interpreter (no stdlib tests, no base site-packages: the venv does not use them)
  mkdir -p "$stage$py_prefix"
  (cd "$py_prefix" && tar cf - --exclude="lib/python$py_ver/test" --exclude="lib/python$py_ver/site-packages" \
     --exclude="lib/python$py_ver/idlelib" --exclude="lib/python$py_ver/tkinter" --exclude='lib/pkgconfig' \
     --exclude='share' --exclude='include' bin lib) | tar xf - -C "$stage$py_prefix"
  mkdir -p "$stage$py_prefix/lib/python$py_ver/site-packages"
  mkdir -p "$stage$venv"
  (cd "$venv" && tar cf - .) | tar xf - -C "$stage$venv"
  # bytecode for everything, so no guest process compiles (12x slower under emulation)
  "$py_exe" -m compileall -q -j 2 "$stage$py_prefix/lib/python$py_ver" "$stage$venv/lib" >/dev/null 2>&1 || true
  # the host programs and every system library the ELF files need
  stage_paths "$stage" "${host_tools[@]}"
  libs=$( { printf '%s\0' "${host_tools[@]}" "$py_exe";
            find "$py_prefix/lib" "$venv" -type f \( -name '*.so' -o -name '*.so.*' \) -print0; } | lib_closure \
          | grep -v -e "^$venv/" -e "^$py_prefix/" || true)
  extra=$(ls /lib/x86_64-linux-gnu/libgcc_s.so.1 /lib/x86_64-linux-gnu/libnss_files.so.2 2>/dev/null || true)
  mapfile -t libarr < <(printf '%s\n' $libs $extra | LC_ALL=C sort -u)
  stage_paths "$stage" "${libarr[@]}"
  # busybox for the shell tools (sh, ps, kill, sleep, grep, ...)
  mkdir -p "$stage/bin" "$stage/sbin" "$stage/usr/bin" "$stage/usr/sbin" "$stage/etc" "$stage/root" \
           "$stage/tmp" "$stage/proc" "$stage/sys" "$stage/dev" "$stage/run"
  cp /bin/busybox "$stage/bin/busybox"
  for applet in $(/bin/busybox --list); do
    [ -e "$stage/bin/$applet" ] || [ -e "$stage/usr/bin/$applet" ] || [ -e "$stage/usr/sbin/$applet" ] \
      || [ -e "$stage/sbin/$applet" ] || ln -s busybox "$stage/bin/$applet"
  done
  printf 'root:x:0:0:root:/root:/bin/sh\n' > "$stage/etc/passwd"
  printf 'root:x:0:\n' > "$stage/etc/group"
  printf '127.0.0.1 localhost\n::1 localhost\n' > "$stage/etc/hosts"
  printf 'passwd: files\ngroup: files\nhosts: files\n' > "$stage/etc/nsswitch.conf"
  /sbin/ldconfig -r "$stage" 2>/dev/null || true
  # matplotlib's font cache, built here: `python -m cantools decode` imports matplotlib, which
  # otherwise builds it in the guest (measured: the decoder's first seconds, during the drive).
  # The cache holds the venv's font paths, the same in the guest.
  if "$venv/bin/python" -c 'import matplotlib' 2>/dev/null; then
    MPLCONFIGDIR="$stage/root/.cache/matplotlib" "$venv/bin/python" -c 'import matplotlib.font_manager' >/dev/null 2>&1 || true
  fi
  rm -f "$cache"/base-*.sqfs "$cache"/base-*.manifest
  mksq "$stage" "$base_img"
  cp "$base_manifest" "$cache/base-$base_key.manifest"
  rm -rf "$stage"
  log "base image built in $(( $(date +%s) - t0 )) s: $(du -h "$base_img" | cut -f1)"
fi

# ---- project image --------------------------------------------------------------------------
project_img="$cache/project-$project_key.sqfs"
if [ -f "$project_img" ] && cmp -s "$project_manifest" "$cache/project-$project_key.manifest"; then
  log "project image: cached ($project_key)"
else
  explain_rebuild project "$project_manifest"
  stage=$(mktemp -d "$cache/stage-project.XXXXXX")
  mkdir -p "$stage$checkout"
  printf '%s\0' "${project_files[@]}" | (cd "$checkout" && cpio -0 -pdm --quiet "$stage$checkout")
  "$venv/bin/python" -m compileall -q -j 2 "$stage$checkout" >/dev/null 2>&1 || true
  rm -f "$cache"/project-*.sqfs "$cache"/project-*.manifest
  mksq "$stage" "$project_img"
  cp "$project_manifest" "$cache/project-$project_key.manifest"
  rm -rf "$stage"
  log "project image built ($project_key)"
fi

# ---- initramfs (every run) ------------------------------------------------------------------
ird=$(mktemp -d "$cache/stage-initrd.XXXXXX")
mkdir -p "$ird/bin" "$ird/dev" "$ird/proc" "$ird/sys" "$ird/newroot" "$ird/lower/base" "$ird/lower/project" "$ird/rw" "$ird/modules"
cp /bin/busybox "$ird/bin/busybox"
for applet in sh mount umount mkdir insmod cat echo sleep poweroff sync chroot ls dmesg grep tail mknod; do
  ln -s busybox "$ird/bin/$applet"
done
modules=(virtio_pci virtio_blk squashfs overlay 9p 9pnet_virtio vcan can_raw can_dev sch_plug sch_netem sch_tbf)
: > "$ird/modules/order"
for m in "${modules[@]}"; do
  modprobe --show-depends -S "$kver" "$m" | awk '$1=="insmod"{print $2}' | while read -r ko; do
    b=$(basename "$ko")
    if ! grep -qx "$b" "$ird/modules/order"; then
      cp "$ko" "$ird/modules/$b"
      echo "$b" >> "$ird/modules/order"
    fi
  done
done
cp "$here/init" "$ird/init"
chmod +x "$ird/init"
initrd="$cache/initramfs.cpio"
(cd "$ird" && find . | cpio -o -H newc --quiet) > "$initrd"
rm -rf "$ird"

cat > "$env_out" <<ENV
BASE_IMG='$base_img'
PROJECT_IMG='$project_img'
INITRD='$initrd'
KERNEL='/boot/vmlinuz-$kver'
BASE_KEY='$base_key'
PROJECT_KEY='$project_key'
ENV
