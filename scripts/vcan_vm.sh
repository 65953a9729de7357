#!/usr/bin/env bash
# vcan_vm.sh - run a command where a real SocketCAN vcan0 exists, even when the
# host kernel has no CAN support: inside a throw-away qemu VM that boots
# Debian's own kernel and sees the host's file system (see issue 5).
#
# Usage: scripts/vcan_vm.sh [OPTIONS] [--] CMD [ARG...]
#
#   --install-deps     apt-get install what is missing (also ABS_BENCH_VM_INSTALL=1)
#   --timeout SECONDS  kill the VM after this long, exit 124 (default 1800,
#                      ABS_BENCH_VM_TIMEOUT)
#   --mem SIZE         guest memory, qemu syntax (default 512M, ABS_BENCH_VM_MEM)
#   --smp N            guest CPUs (default: min(host cores, 2), ABS_BENCH_VM_SMP)
#   -h, --help         show this text
#
# Inside the VM: vcan0 and vcan1 are up, lo is up, the host's / is visible
# read-only with a RAM overlay for writes, the project's checkout (the folder
# holding scripts/) is shared writable, so files CMD writes there are on the
# host afterwards. CMD runs in the caller's directory when that lies inside
# the checkout, else in the checkout's root, with the caller's PATH,
# VIRTUAL_ENV, HOME and a few more (add names in ABS_BENCH_VM_ENV). Its stdout
# and stderr, merged, stream to this script's stdout; timings go to stderr.
#
# Exit status: CMD's own; 124 on timeout; 130/143 when interrupted; 125 when
# the VM could not be set up or died before CMD finished; 2 on bad usage.
#
# Cache: ABS_BENCH_VM_CACHE (default ~/.cache/abs-bench-vm) keeps the kernel
# pieces and the initramfs, so only the first run needs the Debian archive.
# ABS_BENCH_VM_KERNEL pins a kernel ABI version (e.g. 6.1.0-58-amd64).
#
# More knobs: ABS_BENCH_VM_ENV="NAME ..." carries more variables in;
# ABS_BENCH_VM_DEBUG=1 keeps the kernel's boot messages in the console log,
# which is always left at $cache/last-console.log.
#
# Known limits: the CPU is emulated (TCG, no usable KVM here), so Python runs
# 15-25x slower than on the host; a host file changed while the VM runs may
# not show inside if the guest had read it already (the overlay keeps it);
# the checkout share is uncached. Start receivers before senders and wait
# for a ready file rather than sleeping. A script started in the background
# by a non-interactive shell has SIGINT ignored, so only SIGTERM stops it.
set -euo pipefail

prog=vcan_vm

die() {
    # One line, so CI logs show the cause without scrolling.
    printf '%s: error: %s\n' "$prog" "$*" >&2
    exit 125
}
note() { printf '%s: %s\n' "$prog" "$*" >&2; }

usage() {
    sed -n '2,/^set -euo/{/^set -euo/d;s/^# \{0,1\}//;p}' "${BASH_SOURCE[0]}"
}

# ---------------------------------------------------------------- options
install_deps=${ABS_BENCH_VM_INSTALL:-0}
timeout_s=${ABS_BENCH_VM_TIMEOUT:-1800}
mem=${ABS_BENCH_VM_MEM:-512M}
host_cpus=$(nproc 2>/dev/null || echo 1)
smp=${ABS_BENCH_VM_SMP:-$((host_cpus < 2 ? host_cpus : 2))}
cache=${ABS_BENCH_VM_CACHE:-${XDG_CACHE_HOME:-${HOME:-/tmp}/.cache}/abs-bench-vm}

while (($#)); do
    case $1 in
    --install-deps) install_deps=1; shift ;;
    --timeout) [[ $# -ge 2 ]] || { usage >&2; exit 2; }; timeout_s=$2; shift 2 ;;
    --timeout=*) timeout_s=${1#*=}; shift ;;
    --mem) [[ $# -ge 2 ]] || { usage >&2; exit 2; }; mem=$2; shift 2 ;;
    --mem=*) mem=${1#*=}; shift ;;
    --smp) [[ $# -ge 2 ]] || { usage >&2; exit 2; }; smp=$2; shift 2 ;;
    --smp=*) smp=${1#*=}; shift ;;
    -h | --help) usage; exit 0 ;;
    --) shift; break ;;
    -*) printf '%s: unknown option %s (try --help)\n' "$prog" "$1" >&2; exit 2 ;;
    *) break ;;
    esac
done
[[ $install_deps == 1 ]] || install_deps=0
if (($# == 0)); then
    if ((install_deps)); then
        set -- true # --install-deps alone: install, fetch the kernel, boot once.
    else
        usage >&2
        exit 2
    fi
fi
[[ $timeout_s =~ ^[0-9]+$ && $timeout_s -gt 0 ]] || die "--timeout wants a whole number of seconds, got '$timeout_s'"
[[ $smp =~ ^[0-9]+$ && $smp -gt 0 ]] || die "--smp wants a positive number, got '$smp'"

[[ -n ${EPOCHREALTIME:-} ]] || die "needs bash 5 or newer"
t_script0=$EPOCHREALTIME
elapsed() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", b - a }'; }

# ----------------------------------------------------------- dependencies
# Debian package that provides each command the script needs on the host.
# can-utils is not needed by the VM itself, but the tests it exists for are.
declare -A pkg_of=(
    [qemu-system-x86_64]=qemu-system-x86
    [busybox]=busybox-static
    [cpio]=cpio
    [depmod]=kmod
    [modprobe]=kmod
    [gzip]=gzip
    [flock]=util-linux
    [xz]=xz-utils
    [candump]=can-utils
)
apt_line="apt-get install -y --no-install-recommends qemu-system-x86 busybox-static can-utils kmod cpio xz-utils"
apt_updated=0

# apt-get with its chatter kept out of the way unless it fails.
apt_quiet() {
    local log rc=0
    log=$(mktemp)
    DEBIAN_FRONTEND=noninteractive apt-get "$@" >"$log" 2>&1 || rc=$?
    ((rc == 0)) || tail -n 15 "$log" >&2
    rm -f "$log"
    return "$rc"
}

# Stale package lists name kernel builds the archive no longer has; a fresh
# machine may have no lists at all.
apt_update_once() {
    ((apt_updated)) && return 0
    apt_updated=1
    [[ $(id -u) == 0 ]] || return 0
    note "apt-get update"
    apt_quiet update || note "warning: apt-get update failed"
}

have() { command -v "$1" >/dev/null 2>&1 || [[ -x /sbin/$1 || -x /usr/sbin/$1 ]]; }

# A dynamically linked busybox cannot run in the initramfs, which has no libc.
busybox_static() {
    local bb
    bb=$(command -v busybox 2>/dev/null) || return 1
    ! ldd "$bb" >/dev/null 2>&1
}

missing_pkgs() {
    local cmd
    local -A want=()
    for cmd in "${!pkg_of[@]}"; do
        have "$cmd" || want[${pkg_of[$cmd]}]=1
    done
    have busybox && ! busybox_static && want[busybox-static]=1
    ((${#want[@]})) && printf '%s\n' "${!want[@]}" | sort
    return 0
}

ensure_deps() {
    local -a missing
    mapfile -t missing < <(missing_pkgs)
    if ((${#missing[@]})) && ((install_deps)); then
        [[ $(id -u) == 0 ]] || die "--install-deps needs root for apt-get (missing: ${missing[*]})"
        have apt-get || die "--install-deps needs apt-get (a Debian host); missing: ${missing[*]}"
        apt_update_once
        local t0=$EPOCHREALTIME
        note "apt-get install ${missing[*]}"
        apt_quiet install -y --no-install-recommends "${missing[@]}" ||
            die "apt-get install ${missing[*]} failed"
        note "installed in $(elapsed "$t0" "$EPOCHREALTIME") s"
        mapfile -t missing < <(missing_pkgs)
    fi
    local p
    for p in "${missing[@]}"; do
        if [[ $p == can-utils ]]; then
            note "warning: can-utils is not installed (candump/canplayer tests will fail); $apt_line"
        else
            die "missing Debian package(s) ${missing[*]}; run: $apt_line (or pass --install-deps)"
        fi
    done
}

ensure_deps
# Root's sbin may be off a normal user's PATH; the guest gets the caller's.
caller_path=$PATH
PATH=$PATH:/usr/sbin:/sbin

# ------------------------------------------------------------ kernel cache
# Modules the guest needs: virtio-pci + 9p for the shares, overlay for the
# writable root, and the CAN stack. The package ships them as loadable modules.
guest_modules=(virtio_pci 9pnet_virtio 9p overlay vcan can-raw can-bcm can-gw can-isotp)
# Only these folders of the ~70 MB image package are extracted (about 12 MB).
module_dirs=(net/can drivers/net/can net/9p fs/9p fs/netfs fs/fscache fs/overlayfs drivers/virtio)

mkdir -p "$cache" || die "cannot create the cache folder $cache"
exec {lock_fd}>"$cache/.lock"
# Serialises parallel runs while they fill the cache; released once booting.
flock "$lock_fd"
# Leftovers of a fetch or build that was interrupted (no one else is in one now).
rm -rf "$cache"/.fetch.* "$cache"/.initrd.*

newest_cached_kernel() {
    local d best=
    for d in "$cache"/kernel/*/.complete; do
        [[ -e $d ]] || continue
        d=${d%/.complete}
        best=$(printf '%s\n%s\n' "$best" "${d##*/}" | sed '/^$/d' | sort -V | tail -n1)
    done
    printf '%s' "$best"
}

resolve_kernel_pkg() {
    # The meta package points at the current versioned image package.
    apt-cache depends linux-image-amd64 2>/dev/null |
        awk '$1 == "Depends:" && $2 ~ /^linux-image-[0-9]/ { print $2; exit }'
}

fetch_kernel() {
    local kpkg kver tmp t0=$EPOCHREALTIME
    if ! have apt-get || ! have dpkg-deb; then die "no kernel cached in $cache and no apt-get/dpkg-deb to fetch one (a Debian host is needed)"; fi
    if [[ -n ${ABS_BENCH_VM_KERNEL:-} ]]; then
        kpkg=linux-image-$ABS_BENCH_VM_KERNEL
    else
        kpkg=$(resolve_kernel_pkg || true)
        if [[ -z $kpkg ]]; then
            apt_update_once
            kpkg=$(resolve_kernel_pkg || true)
        fi
        [[ -n $kpkg ]] || die "cannot resolve linux-image-amd64 to a kernel package (apt-get update, or check the Debian sources)"
    fi
    kver=${kpkg#linux-image-}
    tmp=$(mktemp -d "$cache/.fetch.XXXXXX")
    note "fetching $kpkg into $cache (first run only)"
    # -o Sandbox::User=root: apt's own user may not write into root's folders.
    if ! (cd "$tmp" && apt-get -o APT::Sandbox::User=root download "$kpkg" >/dev/null 2>&1); then
        apt_update_once
        (cd "$tmp" && apt_quiet -o APT::Sandbox::User=root download "$kpkg") || true
    fi
    local deb
    deb=$(find "$tmp" -maxdepth 1 -name '*.deb' -print -quit)
    [[ -n $deb ]] || { rm -rf "$tmp"; die "kernel package $kpkg is not downloadable (apt-get download failed)"; }
    local -a members=("./boot/vmlinuz-$kver" "./lib/modules/$kver/modules.order"
        "./lib/modules/$kver/modules.builtin" "./lib/modules/$kver/modules.builtin.modinfo")
    local m
    for m in "${module_dirs[@]}"; do members+=("./lib/modules/$kver/kernel/$m"); done
    mkdir -p "$tmp/x"
    dpkg-deb --fsys-tarfile "$deb" | tar -x -C "$tmp/x" "${members[@]}" ||
        { rm -rf "$tmp"; die "cannot extract the kernel and modules from $deb"; }
    # The package leaves modules.dep to its postinst, which we never run.
    depmod -b "$tmp/x" "$kver" || { rm -rf "$tmp"; die "depmod failed for $kver"; }
    mkdir -p "$cache/kernel"
    rm -rf "$cache/kernel/$kver"
    mkdir -p "$tmp/k"
    mv "$tmp/x/boot/vmlinuz-$kver" "$tmp/k/vmlinuz"
    mv "$tmp/x/lib" "$tmp/k/lib"
    touch "$tmp/k/.complete"
    mv "$tmp/k" "$cache/kernel/$kver"
    rm -rf "$tmp"
    note "kernel $kver cached in $(elapsed "$t0" "$EPOCHREALTIME") s"
}

kver=${ABS_BENCH_VM_KERNEL:-$(newest_cached_kernel)}
if [[ -z $kver || ! -e $cache/kernel/$kver/.complete ]]; then
    fetch_kernel
    kver=${ABS_BENCH_VM_KERNEL:-$(newest_cached_kernel)}
fi
kdir=$cache/kernel/$kver
[[ -e $kdir/.complete ]] || die "kernel $kver missing from $cache after fetching"

# Under TCG the guest needs about 10 s just to unpack the xz-compressed
# bzImage. Unpacked once here, the ELF kernel boots straight through its PVH
# entry point (qemu -kernel accepts that) and the boot takes a few seconds.
unpack_kernel() {
    local off
    have xz || return 1
    off=$(LC_ALL=C grep -obUaP -m1 '\xfd7zXZ\x00' "$kdir/vmlinuz" | awk -F: 'NR == 1 { print $1 }')
    [[ -n $off ]] || return 1
    # Not a pipe: xz stops at the stream's end, and pipefail would count tail's SIGPIPE.
    xz -dc --single-stream <(tail -c +$((off + 1)) "$kdir/vmlinuz") >"$kdir/vmlinux.tmp" 2>/dev/null ||
        return 1
    # The XEN_ELFNOTE_PHYS32_ENTRY note (type 0x12, name "Xen") marks a PVH kernel.
    LC_ALL=C grep -qaP '\x04\x00\x00\x00\x08\x00\x00\x00\x12\x00\x00\x00Xen\x00' \
        "$kdir/vmlinux.tmp" || return 1
    mv "$kdir/vmlinux.tmp" "$kdir/vmlinux"
}
if [[ ! -e $kdir/vmlinux && ! -e $kdir/.no-pvh ]]; then
    unpack_kernel || { rm -f "$kdir/vmlinux.tmp"; touch "$kdir/.no-pvh"; note "booting the compressed kernel (slower): cannot unpack it for PVH"; }
fi
kernel_image=$kdir/vmlinuz
[[ -e $kdir/vmlinux ]] && kernel_image=$kdir/vmlinux

# --------------------------------------------------------------- initramfs
# PID 1 of the guest. It stays in the initramfs (busybox) and chroots into
# the host's file system for the command, so it can still write the exit
# status and power off whatever the command does. Per-run data comes from
# the control share (tag ctl), so this text, and the cached image, only
# change with the script.
# shellcheck disable=SC2016 # expanded by the guest's shell, not here
init_script='#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
ctl_ok=0
fail() {
    echo "vcan_vm guest: $*" >&2
    if [ "$ctl_ok" = 1 ]; then echo "$*" > /ctl/error; sync; fi
    poweroff -f
}
while read -r m; do insmod "/modules/$m" || fail "insmod $m failed"; done < /modules.list
o9p="trans=virtio,version=9p2000.L,msize=512000"
mkdir -p /ctl /lower /rw /newroot
mount -t 9p -o "$o9p" ctl /ctl || fail "cannot mount the control share"
ctl_ok=1
read -r checkout < /ctl/checkout
# No cache=loose: it bought no measurable speed here and would hide host
# edits from the guest even more than the overlay already may.
mount -t 9p -o "$o9p,ro" hostroot /lower || fail "cannot mount the host root"
mount -t tmpfs -o mode=0755 rw /rw
mkdir -p /rw/upper /rw/work
mount -t overlay -o lowerdir=/lower,upperdir=/rw/upper,workdir=/rw/work overlay /newroot ||
    fail "cannot mount the overlay root"
r=/newroot
mount -t proc proc $r/proc
mount -t sysfs sysfs $r/sys
mount -t devtmpfs devtmpfs $r/dev
mkdir -p $r/dev/pts $r/dev/shm
mount -t devpts -o gid=5,mode=620,ptmxmode=666 devpts $r/dev/pts
mount -t tmpfs -o mode=1777 shm $r/dev/shm
mount -t tmpfs -o mode=1777 tmp $r/tmp
mount -t tmpfs -o mode=0755 run $r/run
# The fresh /tmp hides host folders the command needs (a venv under /tmp):
# show them again, read-only, straight from the host root.
while read -r keep; do
    [ -d "/lower$keep" ] || continue
    mkdir -p "$r$keep"
    mount --bind "/lower$keep" "$r$keep"
done < /ctl/keep
# mkdir: the checkout may itself live under the fresh /tmp.
mkdir -p "$r$checkout"
mount -t 9p -o "$o9p" checkout "$r$checkout" || fail "cannot mount the checkout at $checkout"
mkdir -p $r/run/abs-vm
mount --bind /ctl $r/run/abs-vm
ip link set lo up
for i in 0 1; do
    ip link add dev vcan$i type vcan || fail "cannot create vcan$i"
    ip link set vcan$i up
done
hostname abs-vm
stty -F /dev/ttyS1 raw -echo
[ -r /ctl/ttysize ] && stty -F /dev/ttyS1 $(cat /ctl/ttysize)
cut -d" " -f1 /proc/uptime > /ctl/started
# The serial line is a terminal; the host'"'"'s stdout may be a pipe or a file.
# Give the command what the host caller really has, so it buffers and
# decorates its output (progress lines, colours) as it would there.
if [ -e /ctl/stdout-is-tty ]; then
    chroot $r /bin/bash /run/abs-vm/stage2.sh < /dev/null > /dev/ttyS1 2>&1
    echo $? > /ctl/rc.tmp
else
    { chroot $r /bin/bash /run/abs-vm/stage2.sh < /dev/null 2>&1; echo $? > /ctl/rc.tmp; } | cat > /dev/ttyS1
fi
mv /ctl/rc.tmp /ctl/rc
cut -d" " -f1 /proc/uptime > /ctl/finished
sync
poweroff -f
'

# Cached per kernel and per content, so an edited script rebuilds it.
modules_order=
for m in "${guest_modules[@]}"; do
    deps=$(modprobe -d "$kdir" -S "$kver" --show-depends "$m" 2>/dev/null) ||
        die "module $m not found in kernel $kver (cache $kdir)"
    modules_order+=$deps$'\n'
done
modules_order=$(awk '$1 == "insmod" && !seen[$2]++ { print $2 }' <<<"$modules_order")
bb=$(command -v busybox)
ird_key=$(printf '%s\n%s\n%s\n' "$init_script" "$modules_order" "$(cksum <"$bb")" | cksum | cut -d' ' -f1)
initrd=$cache/initramfs-$kver-$ird_key.cpio.gz
if [[ ! -s $initrd ]]; then
    stage=$(mktemp -d "$cache/.initrd.XXXXXX")
    mkdir -p "$stage"/{bin,modules,proc,sys,dev}
    cp "$bb" "$stage/bin/busybox"
    : >"$stage/modules.list"
    while read -r ko; do
        cp "$ko" "$stage/modules/"
        printf '%s\n' "${ko##*/}" >>"$stage/modules.list"
    done <<<"$modules_order"
    printf '%s' "$init_script" >"$stage/init"
    chmod 0755 "$stage/init"
    (cd "$stage" && find . -print0 | cpio --null -o -H newc --quiet | gzip -1) >"$initrd.tmp"
    mv "$initrd.tmp" "$initrd"
    rm -rf "$stage"
fi
# Images of other script versions go once unused for a week; not sooner, as
# another checkout's run may be about to boot one.
touch "$initrd"
find "$cache" -maxdepth 1 -name 'initramfs-*.cpio.gz' -mtime +7 -delete
flock -u "$lock_fd"

# ------------------------------------------------------------ run folder
checkout=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)
[[ $checkout != *$'\n'* ]] || die "the checkout path contains a newline"
here=$(pwd -P)
if [[ $here == "$checkout" || $here == "$checkout"/* ]]; then workdir=$here; else workdir=$checkout; fi

# Run folders of runs that were SIGKILLed (no trap ran) are swept here.
for stale in "${TMPDIR:-/tmp}"/abs-vm.*/pid; do
    [[ -f $stale ]] || continue
    kill -0 "$(<"$stale")" 2>/dev/null || rm -rf "${stale%/pid}"
done
run=$(mktemp -d "${TMPDIR:-/tmp}/abs-vm.XXXXXX")
echo $$ >"$run/pid"
qemu_pid=
# shellcheck disable=SC2317 # reached through the traps below
cleanup() {
    local rc=$?
    trap - EXIT INT TERM HUP
    if [[ -n $qemu_pid ]] && kill -0 "$qemu_pid" 2>/dev/null; then
        kill -TERM "$qemu_pid" 2>/dev/null || true
        local i
        for ((i = 0; i < 50; i++)); do
            kill -0 "$qemu_pid" 2>/dev/null || break
            sleep 0.1
        done
        kill -KILL "$qemu_pid" 2>/dev/null || true
        wait "$qemu_pid" 2>/dev/null || true
    fi
    [[ -f $run/console.log ]] && cp "$run/console.log" "$cache/last-console.log" 2>/dev/null
    rm -rf "$run"
    exit "$rc"
}
trap cleanup EXIT
trap 'note "interrupted, stopping the VM"; exit 130' INT
trap 'note "terminated, stopping the VM"; exit 143' TERM
trap 'exit 129' HUP

mkdir -p "$run/ctl"
printf '%s\n' "$checkout" >"$run/ctl/checkout"
# Host folders under /tmp that the guest's own /tmp would hide: the venv,
# PATH entries, and the venv of a command given by absolute path.
{
    keeps=("${VIRTUAL_ENV:-}")
    IFS=: read -r -a path_dirs <<<"$caller_path"
    keeps+=("${path_dirs[@]}")
    [[ $1 == /* ]] && keeps+=("$(dirname "$(dirname "$1")")")
    for k in "${keeps[@]}"; do
        [[ -n $k && -d $k ]] || continue
        k=$(cd "$k" && pwd -P)
        if [[ $k == /tmp/* && $k != *$'\n'* ]]; then printf '%s\n' "$k"; fi
    done | sort -u
} >"$run/ctl/keep"
[[ -t 1 ]] && : >"$run/ctl/stdout-is-tty"
if [[ -t 1 ]] && size=$(stty size 2>/dev/null </dev/tty); then
    # shellcheck disable=SC2086 # "ROWS COLS" is meant to split
    printf 'rows %s cols %s\n' ${size} >"$run/ctl/ttysize"
fi

# The guest's environment: what a command usually relies on, nothing that
# belongs to this host session (display, agent sockets, ...).
env_names=(PATH VIRTUAL_ENV HOME USER LOGNAME LANG LC_ALL LC_CTYPE TZ CI
    PYTHONPATH PYTHONHASHSEED PYTHONUNBUFFERED PYTHONDONTWRITEBYTECODE PYTEST_ADDOPTS
    NO_COLOR FORCE_COLOR PY_COLORS)
read -r -a extra_env <<<"${ABS_BENCH_VM_ENV:-}"
env_names+=("${extra_env[@]}")
{
    echo '#!/bin/bash'
    echo '# Written by vcan_vm.sh for one run; executed by the guest in the chroot.'
    printf 'export PATH=%q\n' "$caller_path"
    for name in "${env_names[@]}"; do
        [[ $name =~ ^[A-Za-z_][A-Za-z0-9_]*$ ]] || die "ABS_BENCH_VM_ENV: bad variable name '$name'"
        [[ $name != PATH && -v $name ]] && printf 'export %s=%q\n' "$name" "${!name}"
    done
    if [[ -t 1 ]]; then printf 'export TERM=%q\n' "${TERM:-dumb}"; else echo 'export TERM=dumb'; fi
    echo 'export ABS_BENCH_IN_VM=1'
    # The kernel hands init HOME=/; a caller without HOME gets root's.
    [[ -v HOME ]] || echo 'export HOME=/root'
    # shellcheck disable=SC2016 # for the guest's bash
    echo '[ -d "$HOME" ] || export HOME=/tmp'
    printf 'cd -- %q || exit 125\n' "$workdir"
    printf 'exec'
    printf ' %q' "$@"
    printf '\n'
} >"$run/ctl/stage2.sh"

# ------------------------------------------------------------------- boot
# tsc=reliable: with 2 vCPUs the kernel finds the TCG TSCs "unsynchronized"
# and falls back to the HPET, whose every read is emulated MMIO; that made
# the smoke tests five times slower. TCG's TSC is derived from one host clock.
# -cpu max: all that TCG can emulate, so no wheel meets a missing instruction.
qemu=(qemu-system-x86_64
    -accel "tcg,thread=multi,tb-size=256" -cpu max -smp "$smp" -m "$mem"
    -nodefaults -no-user-config -display none -monitor none -no-reboot
    -kernel "$kernel_image" -initrd "$initrd"
    -append "console=ttyS0 ${ABS_BENCH_VM_DEBUG:+ignore_loglevel }quiet loglevel=4 panic=-1 mitigations=off random.trust_cpu=on tsc=reliable"
    # ttyS0: kernel and init messages, kept for diagnosis; ttyS1: the command.
    -chardev "file,id=con,path=$run/console.log" -serial chardev:con
    -chardev "stdio,id=out,signal=off" -serial chardev:out
    -fsdev "local,id=hostroot,path=/,security_model=none,readonly=on,multidevs=remap"
    -device "virtio-9p-pci,fsdev=hostroot,mount_tag=hostroot"
    -fsdev "local,id=checkout,path=$checkout,security_model=none,multidevs=remap"
    -device "virtio-9p-pci,fsdev=checkout,mount_tag=checkout"
    -fsdev "local,id=ctl,path=$run/ctl,security_model=none"
    -device "virtio-9p-pci,fsdev=ctl,mount_tag=ctl"
)
# Kill qemu even if this script itself is SIGKILLed and cannot clean up.
launcher=()
if setpriv --help 2>/dev/null | grep -q -- --pdeathsig; then
    launcher=(setpriv --pdeathsig KILL --)
fi

note "booting kernel $kver (TCG, ${smp} CPU, $mem) for: $*"
t_boot0=$EPOCHREALTIME
# stdin from /dev/null: the terminal stays ours, so Ctrl-C reaches this script.
"${launcher[@]}" "${qemu[@]}" </dev/null 2>"$run/qemu.err" &
qemu_pid=$!

t_started=
deadline=$((SECONDS + timeout_s))
while kill -0 "$qemu_pid" 2>/dev/null; do
    if [[ -z $t_started && -e $run/ctl/started ]]; then
        t_started=$EPOCHREALTIME
        note "booted in $(elapsed "$t_boot0" "$t_started") s"
    fi
    if ((SECONDS >= deadline)); then
        note "error: timeout after ${timeout_s} s, killing the VM"
        exit 124
    fi
    sleep 0.2
done
qemu_rc=0
wait "$qemu_pid" || qemu_rc=$?
qemu_pid=
t_end=$EPOCHREALTIME
[[ -n $t_started ]] || t_started=$t_end

if [[ -e $run/ctl/rc ]]; then
    rc=$(<"$run/ctl/rc")
    note "command exited $rc after $(elapsed "$t_started" "$t_end") s (boot $(elapsed "$t_boot0" "$t_started") s, total $(elapsed "$t_script0" "$t_end") s)"
    exit "$rc"
fi

# The VM ended without the command's status: say why as well as we can.
reason="VM stopped before the command finished"
[[ -s $run/ctl/error ]] && reason="guest: $(head -n1 "$run/ctl/error")"
[[ -s $run/qemu.err ]] && note "qemu: $(tail -n 3 "$run/qemu.err" | tr '\n' ' ')"
if [[ -s $run/console.log ]]; then
    note "last console lines (full log: $cache/last-console.log):"
    tail -n 20 "$run/console.log" | tr -d '\r' >&2
fi
die "$reason (qemu exit $qemu_rc)"
