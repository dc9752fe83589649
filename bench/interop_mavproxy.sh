#!/usr/bin/env bash
# MAVProxy 1.8.75 against a live, signed SIL (issue 17): the checks of tests/test_interop.py, with the
# real ground station, headless. Prints PASS/FAIL per check; exit 0 when all pass.
#
#   bench/interop_mavproxy.sh            (MAVPROXY_VENV=/tmp/mavproxy-venv, installed there if missing)
#
# MAVProxy lives in a venv of its own (about 650 MB: vtk, opencv), never in the project's install.
# Session A runs MAVProxy as installed (no mode table of ours, no key): its commands must not get in.
# Session B gives it the mission key (`signing key PASSPHRASE`, the key made with
# `craterhaul gcs keygen --passphrase-stdin`) and our mode names (`craterhaul gcs mode-map` as
# ~/.pymavlink/custom_mode_map.json, with HOME pointed at a scratch directory).
# What the robots did is read from the robots, through `craterhaul gcs --from RUN`. MAVProxy first asks
# for parameters by MAVFTP, which the robots do not serve: it falls back to PARAM_REQUEST_LIST after a
# timeout, hence the wait after `param fetch`.
set -u
ROOT=$(cd "$(dirname "$0")/.." && pwd)
CRATERHAUL="$ROOT/.venv/bin/craterhaul"
VENV=${MAVPROXY_VENV:-/tmp/mavproxy-venv}
WORK=$(mktemp -d "${TMPDIR:-/tmp}/interop-mavproxy.XXXXXX")
PORT=$("$ROOT/.venv/bin/python" -c 'import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
FAILED=0
SIL_PID=""

check() {  # check NAME CONDITION-EXIT-CODE [DETAIL]
    if [ "$2" -eq 0 ]; then echo "PASS  $1"; else echo "FAIL  $1${3:+  ($3)}"; FAILED=$((FAILED + 1)); fi
}

stop_sil() {
    if [ -n "$SIL_PID" ] && kill -0 "$SIL_PID" 2>/dev/null; then
        kill -INT "$SIL_PID"
        wait "$SIL_PID"
    fi
    SIL_PID=""
}
trap stop_sil EXIT

if [ ! -x "$VENV/bin/mavproxy.py" ]; then
    echo "installing MAVProxy 1.8.75 into $VENV (large)"
    if ! { python3 -m venv "$VENV" && "$VENV/bin/pip" install -q MAVProxy==1.8.75; } > "$WORK/install.log" 2>&1; then
        echo "FAIL  install MAVProxy: $(tail -1 "$WORK/install.log")"
        exit 2
    fi
fi
echo "MAVProxy $("$VENV/bin/pip" show MAVProxy 2>/dev/null | sed -n 's/^Version: //p'), pymavlink" \
     "$("$VENV/bin/pip" show pymavlink 2>/dev/null | sed -n 's/^Version: //p'); work dir $WORK"

# A signed mission whose key MAVProxy can type: SHA-256 of a passphrase.
PASSPHRASE="interop-$RANDOM-$RANDOM-$RANDOM"
printf '%s\n' "$PASSPHRASE" | "$CRATERHAUL" gcs keygen "$WORK/mission.key" --passphrase-stdin > /dev/null || exit 2
sed 's/^time_limit_s = .*/time_limit_s = 900.0/' "$ROOT/mission_profiles/climb_up_15deg.toml" > "$WORK/profile.toml"
printf '\n[mavlink]\nkey_file = "mission.key"\n' >> "$WORK/profile.toml"
mkdir -p "$WORK/home-bare" "$WORK/home-mapped/.pymavlink"
"$CRATERHAUL" gcs mode-map > "$WORK/home-mapped/.pymavlink/custom_mode_map.json"

"$CRATERHAUL" sil "$WORK/profile.toml" --out "$WORK/run" --realtime --quiet \
    --mavlink-out "udpout:127.0.0.1:$PORT" > "$WORK/sil.log" 2>&1 &
SIL_PID=$!
for _ in $(seq 60); do [ -f "$WORK/run/bus.json" ] && break; sleep 0.5; done

gcs() { "$CRATERHAUL" gcs --from "$WORK/run" "$@" 2>&1; }
robot0() {  # robot0 FIELD: one field of robot 0 from `gcs status --json` (counters.* for a counter)
    "$CRATERHAUL" gcs --from "$WORK/run" status --json 2>/dev/null | "$ROOT/.venv/bin/python" -c "
import json, sys
row = next(r for r in json.loads(sys.stdin.readline()) if r['robot'] == 0)
for part in sys.argv[1].split('.'):
    row = row[part]
print(row)" "$1"
}

mavproxy() {  # mavproxy HOME LOG COMMAND... ; "@N" waits N seconds between commands
    local home=$1 log=$2
    shift 2
    {
        for item in "$@"; do
            case $item in @*) sleep "${item#@}" ;; *) printf '%s\n' "$item" ;; esac
        done
        sleep 1
    } | HOME="$home" MAVLINK20=1 timeout 150 "$VENV/bin/mavproxy.py" --master="udpin:127.0.0.1:$PORT" \
        --state-basedir="$WORK" --streamrate=-1 > "$log" 2>&1
}

# The robots on the bus first: MAVProxy's mode table is ArduPlane's until it hears a HEARTBEAT.
for _ in $(seq 60); do case $(robot0 mode 2>/dev/null) in ""|"?") sleep 1 ;; *) break ;; esac; done

# -- session A: stock MAVProxy, no key ------------------------------------------------------------------
mavproxy "$WORK/home-bare" "$WORK/mavproxy-a.log" @5 "vehicle 1:1" @2 "mode HOLD" @1 \
    "long 31103" @1 "param set HOP_ATTEMPTS 9" @3 "status HEARTBEAT" @1
A=$WORK/mavproxy-a.log
grep -q "Mode(2)" "$A" && ! grep -Eq "LEARNING|STEERING|ACRO" "$A"
check "A1 stock mode names: CLIMB shows as Mode(2), never a rover's name" $? "$(grep -o 'Mode[^>]*>' "$A" | sort -u | tr '\n' ' ')"
grep -q "No mode mapping available" "$A"
check "A2 'mode HOLD' without our table sends nothing wrong (No mode mapping available)" $?
[ "$(robot0 mode)" != "HOLD" ] && ! grep -q "Got COMMAND_ACK: 31103" "$A"
check "A3 unsigned HOLD from MAVProxy rejected (robot 0 not HOLD, no ACK)" $? "robot 0 mode $(robot0 mode)"
grep -q "Unable to find parameter 'HOP_ATTEMPTS'" "$A" && ! gcs params 0 HOP_ATTEMPTS | grep -q "HOP_ATTEMPTS = 9"
check "A4 unsigned MAVProxy gets no parameter list (rejected at the bridge) and sets none" $? \
      "$(gcs params 0 HOP_ATTEMPTS)"

# -- session B: MAVProxy with the mission key and our mode table -----------------------------------------
REJECTED_BEFORE=$(robot0 counters.commands_rejected)
ACCEPTED_BEFORE=$(robot0 counters.commands_accepted)
mavproxy "$WORK/home-mapped" "$WORK/mavproxy-b.log" @2 "signing key $PASSPHRASE" @6 "vehicle 1:1" @1 \
    "param fetch" @12 "param set HOP_ATTEMPTS 7" @3 "mode HOLD" @3 "status HOME_POSITION" @1 "mode HOP" @3 \
    "mode CLIMB" @2 "long 31103" @3
B=$WORK/mavproxy-b.log
grep -Eq "CLIMB>|HOLD>|Mode (CLIMB|HOLD)" "$B"
check "B1 with 'gcs mode-map' MAVProxy names our modes" $? "$(grep -o '[A-Z_()0-9]*>' "$B" | sort -u | tr '\n' ' ')"
gcs params 0 HOP_ATTEMPTS | grep -q "HOP_ATTEMPTS = 7"
check "B2 'param set HOP_ATTEMPTS 7' (REAL32) taken by the INT32 parameter" $? "$(gcs params 0 HOP_ATTEMPTS)"
grep -q "DO_SET_MODE: ACCEPTED" "$B"
check "B3 signed 'mode HOLD' ACCEPTED" $?
grep -q "HOME_POSITION {" "$B"
check "B4 HOME_POSITION answered (MAVProxy asks every 2 s)" $?
grep -q "HOP needs a target" "$B" && grep -q "DO_SET_MODE: DENIED" "$B"
check "B5 'mode HOP' refused with a reason (STATUSTEXT and DENIED)" $?
grep -Eq "COMMAND_ACK \{command : 31103, result : 0" "$B" && [ "$(robot0 mode)" = "HOLD" ]
check "B6 signed HOLD (long 31103) ACCEPTED and robot 0 in HOLD" $? "robot 0 mode $(robot0 mode)"
REJECTED=$(( $(robot0 counters.commands_rejected) - REJECTED_BEFORE ))
ACCEPTED=$(( $(robot0 counters.commands_accepted) - ACCEPTED_BEFORE ))
[ "$REJECTED" -eq 1 ]
check "B7 robot 0 refused only 'mode HOP' in session B ($REJECTED refused, $ACCEPTED accepted)" $?

stop_sil
"$ROOT/.venv/bin/python" - "$WORK/run/summary.json" <<'EOF'
import json, sys
bridge = json.load(open(sys.argv[1]))["mavlink"]["bridge"]
print("bridge counts:", json.dumps(bridge, sort_keys=True))
sys.exit(0 if bridge.get("rejected_unsigned", 0) >= 2 and not bridge.get("rejected_bad_signature") else 1)
EOF
check "C1 the bridge counted session A's unsigned frames and no bad signature" $?
echo "logs in $WORK; $FAILED check(s) failed"
[ "$FAILED" -eq 0 ]
