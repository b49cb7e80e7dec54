#!/usr/bin/env bash
# Builds what tests/vivid/guest.py boots: Debian's own amd64 kernel (downloaded with
# `apt-get download`, unpacked, never installed) and an initramfs of busybox, the virtio,
# 9p and vivid modules and tests/vivid/init. Everything is cached under
#   ${TRISCAN_VIVID_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/triscan-vivid}/KERNELVERSION/
# so that a second run only checks the cache. On success it prints two lines on stdout,
#   kernel PATH
#   initrd PATH
# and progress on stderr; on failure one line saying what is missing, and exits 1.
#
# Environment: TRISCAN_VIVID_CACHE (cache folder), TRISCAN_VIVID_KERNEL (a kernel version
# such as 6.1.0-58-amd64 instead of the one linux-image-amd64 depends on),
# TRISCAN_VIVID_BUSYBOX (a static busybox instead of /bin/busybox).
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
init_script=$here/init
busybox=${TRISCAN_VIVID_BUSYBOX:-/bin/busybox}
cache=${TRISCAN_VIVID_CACHE:-${XDG_CACHE_HOME:-${HOME:?neither HOME nor TRISCAN_VIVID_CACHE is set}/.cache}/triscan-vivid}
# Load order matters only in that each module's dependencies come first (modprobe says
# which); init loads vivid itself last, with the options guest.py asks for.
modules=(virtio_pci virtio_rng 9pnet_virtio 9p vivid)
export PATH=$PATH:/usr/sbin:/sbin  # depmod and modprobe, for users without sbin in PATH
export LC_ALL=C

die() { echo "build.sh: $*" >&2; exit 1; }
say() { echo "build.sh: $*" >&2; }
need() {  # need COMMAND PACKAGE
    command -v "$1" >/dev/null 2>&1 || die "$1 is not installed (apt-get install $2; ./install.sh does)"
}

# ------------------------------------------------------------------- what is needed here
[ "$(uname -m)" = x86_64 ] || die "the vivid guest is an x86_64 one; this machine is $(uname -m)"
[ -f "$init_script" ] || die "$init_script is missing"
for tool in cpio:cpio sha256sum:coreutils flock:util-linux; do need "${tool%%:*}" "${tool#*:}"; done
[ -x "$busybox" ] || die "$busybox is missing (apt-get install busybox-static; ./install.sh does)"
# A dynamically linked busybox (package busybox) cannot run in an initramfs without libc.
if head -c 8192 "$busybox" | grep -qa 'ld-linux'; then
    die "$busybox is dynamically linked (apt-get install busybox-static; ./install.sh does)"
fi

mkdir -p "$cache" 2>/dev/null || die "cannot create the cache folder $cache"
exec 9>"$cache/.lock"
flock -w 900 9 || die "another build.sh holds $cache/.lock for more than 15 minutes"

# ------------------------------------------------------------------- which kernel
updated=no
apt_update() {  # once, and only where we may: a clean CI machine can have stale lists
    [ "$updated" = no ] && [ "$(id -u)" -eq 0 ] || return 1
    updated=yes
    say "apt-get update (to find the kernel package)"
    apt-get update -qq >/dev/null 2>&1
}
apt_kernel() {
    apt-cache depends linux-image-amd64 2>/dev/null \
        | awk '$1 == "Depends:" && $2 ~ /^linux-image-[0-9]/ { sub(/^linux-image-/, "", $2); print $2; exit }'
}
cached_kernel() {  # the newest fully built kernel in the cache, for machines without apt lists
    local d
    for d in "$cache"/*/complete; do [ -e "$d" ] && basename "$(dirname "$d")"; done | sort -V | tail -n 1
}

# apt-cache takes most of a second (Debian's images keep no pkgcache.bin): ask it again
# only when apt's lists have changed since it last answered.
lists_stamp=$(stat -c %Y /var/lib/apt/lists 2>/dev/null || echo none)
kver=${TRISCAN_VIVID_KERNEL:-}
if [ -z "$kver" ] && [ -f "$cache/apt-kernel" ]; then
    read -r stamp known <"$cache/apt-kernel" || true
    [ "${stamp:-}" = "$lists_stamp" ] && [ -e "$cache/${known:-}/complete" ] && kver=$known
fi
if [ -z "$kver" ]; then
    need apt-cache apt
    kver=$(apt_kernel)
    [ -z "$kver" ] || echo "$lists_stamp $kver" >"$cache/apt-kernel"
    [ -n "$kver" ] || kver=$(cached_kernel)
    if [ -z "$kver" ] && apt_update; then kver=$(apt_kernel); fi
    [ -n "$kver" ] || die "apt-cache knows no linux-image-amd64 (run apt-get update)"
fi
kdir=$cache/$kver

# ------------------------------------------------------------------- kernel and modules
if [ ! -e "$kdir/complete" ]; then
    need apt-get apt
    need dpkg-deb dpkg
    need depmod kmod
    need modprobe kmod
    rm -rf "$kdir"
    work=$(mktemp -d "$cache/.work.XXXXXX")
    trap 'rm -rf "$work"' EXIT
    say "downloading the kernel package for $kver"
    got=""
    for attempt in 1 2; do
        for pkg in "linux-image-$kver" "linux-image-$kver-unsigned"; do
            if (cd "$work" && apt-get download -q -o APT::Sandbox::User=root "$pkg") \
                    >"$work/download.log" 2>&1; then
                got=$pkg
                break 2
            fi
        done
        [ "$attempt" = 1 ] && apt_update || break
    done
    [ -n "$got" ] || die "cannot download linux-image-$kver (nor its -unsigned variant):" \
        "$(grep -E '^(E|W):' "$work/download.log" | tail -n 1)"
    say "unpacking $got"
    dpkg-deb -x "$work"/*.deb "$work/tree" || die "dpkg-deb cannot unpack $(basename "$work"/*.deb)"
    vmlinuz=$work/tree/boot/vmlinuz-$kver
    [ -f "$vmlinuz" ] || die "$got has no boot/vmlinuz-$kver"
    # The package ships no modules.dep (its postinst runs depmod): make one for a base
    # holding the modules at lib/modules/VERSION, wherever the package put them.
    order=$(find "$work/tree" -path "*/modules/$kver/modules.order" -print -quit)
    [ -n "$order" ] || die "$got has no modules/$kver folder"
    mkdir -p "$work/base/lib/modules"
    mv "$(dirname "$order")" "$work/base/lib/modules/$kver"
    depmod -b "$work/base" "$kver" || die "depmod failed on the modules of $got"

    stage=$work/kernel
    mkdir -p "$stage/modules"
    : >"$stage/modules.list"
    declare -A seen=()
    n=0
    for mod in "${modules[@]}"; do
        deps=$(modprobe --show-depends --ignore-install -d "$work/base" -S "$kver" "$mod" 2>&1) \
            || die "kernel $kver has no module $mod ($deps)"
        while read -r verb path _; do
            [ "$verb" = insmod ] || continue  # "builtin NAME": nothing to load
            [ -z "${seen[$path]:-}" ] || continue
            seen[$path]=1
            name=$(basename "$path")
            name=${name%%.ko*}
            file=$(printf '%02d-%s.ko' "$n" "$name")
            n=$((n + 1))
            # busybox insmod cannot read compressed modules: store them plain.
            case "$path" in
                *.ko) cp "$path" "$stage/modules/$file" ;;
                *.ko.xz) need xz xz-utils; xz -dc "$path" >"$stage/modules/$file" ;;
                *.ko.zst) need zstd zstd; zstd -qdc "$path" >"$stage/modules/$file" ;;
                *.ko.gz) gzip -dc "$path" >"$stage/modules/$file" ;;
                *) die "module $path of $kver is in a format this script does not know" ;;
            esac
            echo "${name//-/_} $file" >>"$stage/modules.list"
        done <<<"$deps"
    done
    grep -q '^vivid ' "$stage/modules.list" || die "kernel $kver has vivid built in, not as a module"
    cp "$vmlinuz" "$stage/vmlinuz"
    echo "$got" >"$stage/package"
    touch "$stage/complete"
    mv "$stage" "$kdir"
    rm -rf "$work"
    trap - EXIT
fi

# ------------------------------------------------------------------- initramfs
# Keyed by everything that goes into it, so that editing init rebuilds it (in a second).
key=$(cat "$init_script" "${BASH_SOURCE[0]}" "$busybox" "$kdir/modules.list" | sha256sum | cut -c1-16)
initrd=$kdir/initrd-$key.cpio
if [ ! -f "$initrd" ]; then
    say "making the initramfs for $kver"
    work=$(mktemp -d "$cache/.work.XXXXXX")
    trap 'rm -rf "$work"' EXIT
    root=$work/root
    mkdir -p "$root"/{bin,dev,proc,sys,host,out,keep,lib}
    cp "$busybox" "$root/bin/busybox"
    cp "$init_script" "$root/init"
    chmod 755 "$root/init" "$root/bin/busybox"
    cp -r "$kdir/modules" "$root/lib/modules"
    cp "$kdir/modules.list" "$root/modules.list"
    # -R 0:0: owned by root in the guest even when a user builds it. There is no
    # /dev/console node (making one needs root): init opens it once devtmpfs is mounted.
    (cd "$root" && find . -print0 | cpio --null -o -H newc -R 0:0 --quiet) >"$work/initrd" \
        || die "cpio failed to make the initramfs"
    rm -f "$kdir"/initrd-*.cpio
    mv "$work/initrd" "$initrd"
    rm -rf "$work"
    trap - EXIT
fi

echo "kernel $kdir/vmlinuz"
echo "initrd $initrd"
