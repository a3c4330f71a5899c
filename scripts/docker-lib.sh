# Shared by scripts/docker-smoke.sh and scripts/docker-test.sh (sourced, not run). Needs Debian's
# docker.io; builds use the classic builder and the host network, which work without a registry.

export DOCKER_BUILDKIT=0

docker_log() { echo "[docker] $*"; }

# A reachable Docker daemon. Without one, and as root with dockerd installed, starts one the way a
# machine without systemd or a bridge needs it (host networking only); its log goes to $1.
docker_ensure_daemon() {
  local log=$1
  if docker info >/dev/null 2>&1; then return 0; fi
  if ! command -v dockerd >/dev/null 2>&1 || [ "$(id -u)" -ne 0 ]; then
    echo "[docker] no Docker daemon: apt-get install docker.io, then start dockerd" >&2
    return 1
  fi
  docker_log "starting dockerd (log: $log)"
  mkdir -p "$(dirname "$log")"
  nohup nice -n 10 dockerd --iptables=false --ip-masq=false --bridge=none --storage-driver=overlay2 >"$log" 2>&1 &
  for _ in $(seq 60); do
    if docker info >/dev/null 2>&1; then return 0; fi
    sleep 1
  done
  echo "[docker] dockerd did not come up; see $log" >&2
  return 1
}

# Makes sure image debian:<version> exists: already there, pulled, or (no registry) built from
# Debian's archive with debootstrap, as a minbase system without apt's lists, like the published
# image. $1 = 12 or 13.
docker_ensure_debian_image() {
  local version=$1 codename
  case $version in
    12) codename=bookworm ;;
    13) codename=trixie ;;
    *) echo "[docker] unknown Debian release '$version' (12, 13)" >&2; return 1 ;;
  esac
  local image="debian:$version"
  if docker image inspect "$image" >/dev/null 2>&1; then
    docker_log "$image: present"
    return 0
  fi
  if timeout 120 docker pull "$image" >/dev/null 2>&1; then
    docker_log "$image: pulled"
    return 0
  fi
  docker_log "$image: no registry; debootstrap $codename from Debian's archive"
  if ! command -v debootstrap >/dev/null 2>&1; then
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends debootstrap >/dev/null
  fi
  local dir
  dir=$(mktemp -d /tmp/stwam-debootstrap.XXXXXX)
  if ! nice -n 10 debootstrap --variant=minbase "$codename" "$dir" http://deb.debian.org/debian >"$dir.log" 2>&1; then
    echo "[docker] debootstrap failed; see $dir.log" >&2
    rm -rf "$dir"
    return 1
  fi
  rm -rf "$dir"/var/lib/apt/lists/* "$dir"/var/cache/apt/*.bin "$dir"/var/cache/apt/archives/*.deb
  # Without PATH in the image config, a Dockerfile's `ENV PATH=...:$PATH` expands to a broken PATH.
  tar -C "$dir" -c . | docker import -c 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' - "$image" >/dev/null
  rm -rf "$dir" "$dir.log"
  docker_log "$image: imported"
}
