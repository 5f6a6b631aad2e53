#!/bin/busybox sh
# /init of the netem VM's initramfs (copied in by tests/vm/build.sh; edit here, then rebuild).
#
# Why: the machines' own kernel has no sch_netem, so fidelity tests boot Debian's stock kernel
# under QEMU/TCG. The VM has no disk of its own: the host's root filesystem comes in read-only
# over virtio-9p (tag "hostroot") and the per-run job directory read-write (tag "job"), so the
# host's Python, virtualenv and repository run unchanged at the same paths. Only the modules
# needed to reach 9p are in this initramfs; the rest of the kernel's modules are bind-mounted
# from the host's copy of the kernel package, so /sbin/modprobe (busybox) can load any of them,
# on demand too (the kernel's request_module runs in this initramfs' root, not the chroot's).
#
# Kernel command line parameters read here:
#   netemvm.moddir=PATH       host path of .../lib/modules (holding <uname -r>/ and modules.dep)
#   netemvm.modules=a,b,c     modules to load before the job runs
#   netemvm.cache=MODE        9p cache mode for the read-only host root (loose, mmap, none)
#   netemvm.keep=p,q          host paths under /tmp, /run or /var/tmp to keep visible (read-only)
# The job share must hold run.sh, which leaves the script's stdout, stderr and exit status ("rc")
# in the share.

/bin/busybox mkdir -p /proc /sys /dev /sbin /usr/bin /usr/sbin /hostroot /lib/modules
/bin/busybox --install -s
export PATH=/sbin:/bin:/usr/sbin:/usr/bin

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev

say() { echo "netemvm-init: [$(cut -d' ' -f1 /proc/uptime)] $*" > /dev/console; }
die() { say "FATAL: $*"; sync; poweroff -f; sleep 5; exit 1; }

MODDIR=""
MODULES=""
KEEP=""
CACHE=loose
for arg in $(cat /proc/cmdline); do
    case "$arg" in
        netemvm.moddir=*) MODDIR="${arg#netemvm.moddir=}" ;;
        netemvm.modules=*) MODULES="$(echo "${arg#netemvm.modules=}" | tr ',' ' ')" ;;
        netemvm.cache=*) CACHE="${arg#netemvm.cache=}" ;;
        netemvm.keep=*) KEEP="$(echo "${arg#netemvm.keep=}" | tr ',' ' ')" ;;
    esac
done

for ko in $(cat /boot-modules/order); do
    insmod "/boot-modules/$ko" || die "insmod $ko failed"
done

say "boot modules loaded"
R=/hostroot
NINEP=trans=virtio,version=9p2000.L,msize=512000
mount -t 9p -o "$NINEP,ro,cache=$CACHE" hostroot "$R" || die "cannot mount host root over 9p"
say "host root mounted"

# Host paths under the VM-private places below (a checkout in /tmp, say) are kept visible:
# held aside now, moved back on top of the tmpfs afterwards.
mkdir -p /keep
i=0
for p in $KEEP; do
    mkdir -p "/keep/$i"
    mount --bind "$R$p" "/keep/$i" || die "cannot keep $p"
    i=$((i + 1))
done
if [ -n "$MODDIR" ]; then
    mount --bind "$R$MODDIR" /lib/modules || die "cannot bind $MODDIR"
    echo /sbin/modprobe > /proc/sys/kernel/modprobe
fi

# Writable, VM-private places on top of the read-only host root.
mount -t proc proc "$R/proc"
mount -t sysfs sysfs "$R/sys"
mount -t devtmpfs devtmpfs "$R/dev"
mkdir -p "$R/dev/pts" "$R/dev/shm"
mount -t devpts devpts "$R/dev/pts"
mount -t tmpfs -o mode=1777 tmpfs "$R/dev/shm"
mount -t tmpfs -o mode=1777 tmpfs "$R/tmp"
mount -t tmpfs -o mode=755 tmpfs "$R/run"
mount -t tmpfs -o mode=1777 tmpfs "$R/var/tmp"
mkdir -p "$R/run/netns" "$R/tmp/netemvm-job"
mount -t 9p -o "$NINEP,rw,cache=none" job "$R/tmp/netemvm-job" || die "cannot mount job share"
i=0
for p in $KEEP; do
    mkdir -p "$R$p"
    mount --move "/keep/$i" "$R$p" || die "cannot put $p back"
    i=$((i + 1))
done

if [ -n "$MODULES" ]; then
    modprobe -a $MODULES || die "modprobe -a $MODULES failed"
    say "modules loaded"
fi
ip link set lo up

say "job start"
chroot "$R" /usr/bin/env -i PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    HOME=/tmp TMPDIR=/tmp LANG=C.UTF-8 PYTHONDONTWRITEBYTECODE=1 \
    /bin/sh /tmp/netemvm-job/run.sh
say "job end rc=$?"
umount "$R/tmp/netemvm-job"
sync
poweroff -f
