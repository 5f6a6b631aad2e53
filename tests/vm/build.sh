#!/usr/bin/env bash
# Build (or reuse) the assets of the netem test VM: a Debian kernel and a busybox initramfs.
#
# Why: the machines' own kernel has no sch_netem, so the shaper's fidelity tests boot Debian's
# stock amd64 kernel under QEMU (TCG, no KVM) and run the host's Python inside it over a
# read-only virtio-9p share of the host's root (see tests/vm/init.sh and tests/vm/netemvm.py).
# The stock kernel, not linux-image-cloud-amd64: the cloud flavour is built without 9p
# (CONFIG_NET_9P is not set), so it cannot see the host's files.
#
# Idempotent: packages are installed only when missing, the kernel package is fetched and
# unpacked once per version, the initramfs is rebuilt only when init.sh or the module list
# changes. Everything lives under $NETEMVM_CACHE (default <repo>/.cache/vm, gitignored).
#
# Usage: tests/vm/build.sh [--refresh]   (--refresh: look for a newer kernel package)
# Env:   NETEMVM_CACHE, NETEMVM_KERNEL_META (default linux-image-amd64),
#        NETEMVM_KERNEL_PKG (pin an exact package, e.g. linux-image-6.1.0-58-amd64)
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
CACHE="${NETEMVM_CACHE:-$REPO/.cache/vm}"
META="${NETEMVM_KERNEL_META:-linux-image-amd64}"
REFRESH=0
[[ "${1:-}" == "--refresh" ]] && REFRESH=1

# Modules the initramfs itself needs to mount the 9p shares, with their dependencies.
BOOT_MODULES=(virtio_pci 9pnet_virtio 9p)
# Debian packages the host needs: qemu (the VM), busybox-static (the initramfs' userland),
# cpio (to pack it), kmod (depmod/modprobe to order the kernel's modules), iproute2 (ip/tc
# inside the VM, run from the host's root), xz-utils (to unpack the kernel image).
PACKAGES=(qemu-system-x86 busybox-static cpio kmod iproute2 xz-utils)

log() { echo "netemvm-build: $*" >&2; }

apt_updated=0
apt_update_once() {
    if [[ $apt_updated == 0 ]]; then
        log "apt-get update"
        apt-get update -qq
        apt_updated=1
    fi
}

install_packages() {
    local missing=() p
    for p in "${PACKAGES[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" \
            || missing+=("$p")
    done
    [[ ${#missing[@]} == 0 ]] && return 0
    log "installing ${missing[*]}"
    apt_update_once
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        "${missing[@]}" >/dev/null
}

# Name of the versioned kernel package the metapackage depends on (linux-image-<ver>-amd64).
resolve_kernel_pkg() {
    if [[ -n "${NETEMVM_KERNEL_PKG:-}" ]]; then
        echo "$NETEMVM_KERNEL_PKG"
        return
    fi
    local pkg
    pkg="$(apt-cache depends "$META" 2>/dev/null | awk '/Depends: linux-image-/{print $2; exit}')"
    if [[ -z "$pkg" ]]; then
        apt_update_once
        pkg="$(apt-cache depends "$META" | awk '/Depends: linux-image-/{print $2; exit}')"
    fi
    [[ -n "$pkg" ]] || { log "cannot resolve the kernel package behind $META"; exit 1; }
    echo "$pkg"
}

# Fetch and unpack one kernel package into $CACHE/kernel/<pkg>, then index its modules.
unpack_kernel() {
    local pkg="$1" dest="$CACHE/kernel/$1"
    [[ -f "$dest/.complete" ]] && return 0
    mkdir -p "$CACHE/dl"
    if ! ls "$CACHE/dl/${pkg}"_*.deb >/dev/null 2>&1; then
        log "downloading $pkg"
        (cd "$CACHE/dl" && apt-get download -o APT::Sandbox::User=root -qq "$pkg") \
            || { apt_update_once; (cd "$CACHE/dl" && apt-get download -qq \
                 -o APT::Sandbox::User=root "$pkg"); }
    fi
    log "unpacking $pkg"
    rm -rf "$dest.tmp"
    mkdir -p "$dest.tmp"
    dpkg -x "$(ls "$CACHE/dl/${pkg}"_*.deb | tail -n1)" "$dest.tmp"
    local ver
    ver="$(ls "$dest.tmp/lib/modules")"
    depmod -b "$dest.tmp" "$ver"
    extract_vmlinux "$dest.tmp/boot/vmlinuz-$ver" "$dest.tmp/boot/vmlinux-$ver" \
        || log "no vmlinux in vmlinuz-$ver: booting the compressed kernel (slower)"
    touch "$dest.tmp/.complete"
    rm -rf "$dest"
    mv "$dest.tmp" "$dest"
}

# Uncompressed ELF vmlinux from a bzImage: QEMU boots it through its PVH entry point, which
# skips SeaBIOS' loader and the kernel's own decompression (about 10 s under TCG here).
extract_vmlinux() {
    local bz="$1" out="$2" magic tool off
    for magic in $'\xfd7zXZ\x00':xz $'\x28\xb5\x2f\xfd':zstd $'\x1f\x8b\x08':gzip; do
        tool="${magic##*:}"
        for off in $(LC_ALL=C grep -abo "${magic%:*}" "$bz" | cut -d: -f1); do
            tail -c +$((off + 1)) "$bz" | "$tool" -dc > "$out" 2>/dev/null || true
            if [[ "$(head -c 4 "$out" | od -An -c | tr -d ' ')" == '177ELF' ]]; then
                return 0
            fi
        done
    done
    rm -f "$out"
    return 1
}

# Pack busybox, init.sh and the 9p module chain into an uncompressed newc cpio.
build_initramfs() {
    local kdir="$1" ver="$2" out="$3" stage ko
    stage="$(mktemp -d "$CACHE/initramfs.XXXXXX")"
    mkdir -p "$stage/bin" "$stage/boot-modules"
    cp /bin/busybox "$stage/bin/busybox"
    install -m 0755 "$HERE/init.sh" "$stage/init"
    : > "$stage/boot-modules/order"
    for ko in $(for m in "${BOOT_MODULES[@]}"; do
                    modprobe -d "$kdir" -S "$ver" --show-depends "$m"
                done | awk '$1 == "insmod" {print $2}'); do
        grep -qx "$(basename "$ko")" "$stage/boot-modules/order" && continue
        cp "$ko" "$stage/boot-modules/"
        basename "$ko" >> "$stage/boot-modules/order"
    done
    (cd "$stage" && find . -print0 | cpio --null -o -H newc --quiet) > "$out.tmp"
    mv "$out.tmp" "$out"
    rm -rf "$stage"
}

main() {
    mkdir -p "$CACHE"
    install_packages

    local pkg
    if [[ $REFRESH == 0 && -z "${NETEMVM_KERNEL_PKG:-}" && -f "$CACHE/current.env" ]]; then
        pkg="$(sed -n 's/^NETEMVM_KERNEL_PKG=//p' "$CACHE/current.env")"
    else
        pkg="$(resolve_kernel_pkg)"
    fi
    unpack_kernel "$pkg"

    local kdir="$CACHE/kernel/$pkg" ver key initrd
    ver="$(ls "$kdir/lib/modules")"
    key="$( (cat "$HERE/init.sh" "$HERE/build.sh"; echo "$ver"; \
             sha256sum /bin/busybox) | sha256sum | cut -c1-16)"
    initrd="$CACHE/initramfs-$key.cpio"
    if [[ ! -f "$initrd" ]]; then
        log "building initramfs $initrd"
        build_initramfs "$kdir" "$ver" "$initrd"
        find "$CACHE" -maxdepth 1 -name 'initramfs-*.cpio' ! -name "$(basename "$initrd")" -delete
    fi

    local kernel="$kdir/boot/vmlinux-$ver"
    [[ -f "$kernel" ]] || kernel="$kdir/boot/vmlinuz-$ver"
    cat > "$CACHE/current.env.tmp" <<EOF
NETEMVM_KERNEL_PKG=$pkg
NETEMVM_KERNEL_VERSION=$ver
NETEMVM_KERNEL=$kernel
NETEMVM_INITRD=$initrd
NETEMVM_MODDIR=$kdir/lib/modules
EOF
    mv "$CACHE/current.env.tmp" "$CACHE/current.env"
    log "ready: $CACHE/current.env ($pkg)"
}

main "$@"
