"""The Lua scripts of the Redis episode store (format 2; the layout is in :mod:`serving.redis_store`).

Every change that touches more than one key, or that must compare before it writes, is one script, so
it is atomic with respect to every other replica and worker; all times come from Redis's ``TIME``.
The scripts return small tables whose first number says what happened (documented above each one);
an episode of the old string format (format 1) answers ``9``, and :mod:`serving.redis_format1`
converts it. What a script call whose reply was lost may have done, for the 503 that says so, is
:data:`OUTCOME`.
"""

from __future__ import annotations

FORMAT = "2"

# What a failed call means for the client: a write whose reply never came may have been applied.
NOTHING_CHANGED = "nothing was changed; retry shortly"
OUTCOME = {
    "save": "the step may have been applied; resend the same body (if it was applied, the resend gets the same action back)",
    "create": "the episode may have been created (unused, it expires after its idle TTL); retry shortly",
    "delete": "the episode may have been ended; resend the DELETE (a 404 then means it was)",
    "convert": "the episode may have been converted to the new format (nothing else changed); retry shortly",
}

NOW = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
"""

# the fields a state is built from, in this order, in every script that returns a state
FIELDS = ("own", "inc", "hdr", "n", "rtg", "tot", "h", "r", "w")
HMGET = "redis.call('HMGET', KEYS[1], " + ", ".join(f"'{f}'" for f in FIELDS) + ")"

# KEYS: state, live, owner set. ARGV: ttl_ms, cap, id, owner cap (0: none), state key prefix, then the
# fields. -> {code, retry_ms, trimmed}; 0 created, 1 exists, 2 full, 3 the owner's cap is reached
CREATE = NOW + """
local trimmed = redis.call('ZREMRANGEBYSCORE', KEYS[2], '-inf', now)
if redis.call('EXISTS', KEYS[1]) == 1 then return {1, 0, trimmed} end
if redis.call('ZCARD', KEYS[2]) >= tonumber(ARGV[2]) then
  local first = redis.call('ZRANGE', KEYS[2], 0, 0, 'WITHSCORES')
  return {2, tonumber(first[2]) - now, trimmed}
end
local owner_cap = tonumber(ARGV[4])
if owner_cap > 0 then
  local n, soonest = 0, -1
  for _, id in ipairs(redis.call('SMEMBERS', KEYS[3])) do
    local pttl = redis.call('PTTL', ARGV[5] .. id)
    if pttl < 0 then redis.call('SREM', KEYS[3], id) else
      n = n + 1
      if soonest < 0 or pttl < soonest then soonest = pttl end
    end
  end
  if n >= owner_cap then return {3, soonest, trimmed} end
  redis.call('SADD', KEYS[3], ARGV[3])
end
redis.call('HSET', KEYS[1], 'f', '""" + FORMAT + """', 'own', ARGV[6], 'inc', ARGV[7], 'hdr', ARGV[8], 'n', ARGV[9],
           'rtg', ARGV[10], 'tot', ARGV[11], 'h', ARGV[12], 'r', ARGV[13], 'w', ARGV[14])
redis.call('PEXPIRE', KEYS[1], ARGV[1])
redis.call('ZADD', KEYS[2], now + tonumber(ARGV[1]), ARGV[3])
return {0, 0, trimmed}
"""

# KEYS: state, live. ARGV: ttl_ms, id, owner ('' = anyone). -> {0} no such episode (or another key's:
# nothing is touched), {9} the old string format (format 1), {2, fields} read (and the idle timer reset)
READ = """
local kind = redis.call('TYPE', KEYS[1]).ok
if kind == 'none' then return {0} end
if kind ~= 'hash' then return {9} end
local s = """ + HMGET + """
if ARGV[3] ~= '' and s[1] ~= ARGV[3] then return {0} end
""" + NOW + """
redis.call('PEXPIRE', KEYS[1], ARGV[1])
redis.call('ZADD', KEYS[2], now + tonumber(ARGV[1]), ARGV[2])
return {2, s}
"""

# KEYS: state, live. ARGV: incarnation, step index n (as read), byte offset of slot n mod K, the record,
# rtg, tot, request hash, response, ttl_ms, id. -> {2} committed; {1, fields} the episode is not that
# incarnation at index n any more (nothing written; fields: as it is now); {0} gone. The one write of
# a step: the record into its slot (the oldest step's, once the window is full) and the counters.
COMMIT = """
local kind = redis.call('TYPE', KEYS[1]).ok
if kind == 'none' then return {0} end
if kind ~= 'hash' then return {1} end
local cur = redis.call('HMGET', KEYS[1], 'inc', 'n', 'w')
if cur[1] ~= ARGV[1] or cur[2] ~= ARGV[2] then return {1, """ + HMGET + """} end
local w, off, rec = cur[3], tonumber(ARGV[3]), ARGV[4]
if #w < off then w = w .. string.rep('\\0', off - #w) end
w = string.sub(w, 1, off) .. rec .. string.sub(w, off + #rec + 1)
redis.call('HSET', KEYS[1], 'n', tostring(tonumber(ARGV[2]) + 1), 'rtg', ARGV[5], 'tot', ARGV[6], 'h', ARGV[7], 'r', ARGV[8], 'w', w)
""" + NOW + """
redis.call('PEXPIRE', KEYS[1], ARGV[9])
redis.call('ZADD', KEYS[2], now + tonumber(ARGV[9]), ARGV[10])
return {2}
"""

# KEYS: state, live. ARGV: id, owner ('' = anyone). -> {0} no such episode (or another key's), {9} old
# format, {2, fields} deleted (the final state)
DELETE = """
local kind = redis.call('TYPE', KEYS[1]).ok
if kind == 'none' then return {0} end
if kind ~= 'hash' then return {9} end
local s = """ + HMGET + """
if ARGV[2] ~= '' and s[1] ~= ARGV[2] then return {0} end
redis.call('DEL', KEYS[1])
redis.call('ZREM', KEYS[2], ARGV[1])
return {2, s}
"""

# KEYS: state. -> {0} none, {2, fields, pttl}, {9, old blob, pttl}
PEEK = """
local kind = redis.call('TYPE', KEYS[1]).ok
if kind == 'hash' then return {2, """ + HMGET + """, redis.call('PTTL', KEYS[1])} end
if kind == 'string' then return {9, redis.call('GET', KEYS[1]), redis.call('PTTL', KEYS[1])} end
return {0}
"""

# KEYS: live. -> live episodes (expired ones not counted; read-only)
COUNT = NOW + """
return redis.call('ZCOUNT', KEYS[1], '(' .. now, '+inf')
"""

# KEYS: live. -> how many expired ids were trimmed
SWEEP = NOW + """
return redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now)
"""

# loaded (SCRIPT LOAD) on every new connection, with the format-1 conversion's (serving/redis_conn.py)
SCRIPTS = (CREATE, READ, COMMIT, DELETE, PEEK, COUNT, SWEEP)
