"""The shared queue: Redis Streams + consumer groups, so API and workers on many machines share one queue.

Selected with ``--broker redis://HOST:6379/0`` (or ``TESSERA_BROKER``).  It
implements exactly the semantics of :mod:`service.queue.base` (the conformance
suite runs against a real ``redis-server``).

Layout (every key starts with the prefix, ``tessera:`` by default; set another
with ``?prefix=NAME`` on the broker URL to share one Redis between farms):

``q:<priority>``        a Stream per priority level; one entry per tile (``j`` job id,
                        ``i`` tile index), XADDed in submission order, consumed by
                        the consumer group ``tessera`` (XREADGROUP, one consumer per
                        worker).  A finished or cancelled tile is XACKed and XDELed.
``prios``               sorted set of the priority levels that have a stream.
``job:<id>``            hash: the job record (+ ``next_event``, ``queued`` tiles).
``tiles:<id>``          hash index -> JSON tile record (state, attempts, lease, entry id, pass,
                        the target it is settled at: base.py, "Passes").
``result:<id>:<index>`` a tile's packed result (``service.tileblob``), one string key a tile.
``state:<id>:<index>``  a progressive tile's state after its latest pass (``renderer.progressive.pack_state``).
``stage:<lease id>:r``  a completion's result (``:s`` its state) on its way in: ``complete_many`` SETs it and
                        the completion script RENAMEs it into place, or drops it if the lease is lost.  A
                        blob never passes through Lua: a script's string (its argument, or a GET inside it)
                        costs Redis time in proportion to its length, where a SET or a RENAME of it costs next
                        to nothing, and a progressive pass completes hundreds of kilobytes a tile
                        (bench/HISTORY.md, "Redis: a tile's bytes out of Lua").  (``res:<id>`` and
                        ``st:<id>``, hashes index -> blob, are where an earlier version kept them: read and
                        expired still, so the jobs it accepted finish and continue.)
``ev:<id>``             the job's event log as a Stream whose entry ids are
                        ``<seq>-0``, so a stream can replay and resume from any seq.
``changes``             a global Stream ``<gid>-0 -> job id`` (capped) that the API's
                        follower reads to wake up open browser streams.
``lz``                  sorted set ``job|index`` -> lease expiry (0 = re-queued tile):
                        the explicit lease records (the authority on expiry: a silence
                        moves these, not the tile record's ``exp``).  ``lid`` /
                        ``lowner`` map lease id -> tile / worker.
``heard``               when a worker's lease or heartbeat call last ran while a tile was leased (base.py, "Outages").
``jobs``, ``st:<status>``, ``batchjobs:<id>``, ``live``, ``livepx``, ``batch:<id>``,
``donet`` (completion times for the tiles/s metric), ``finalize`` (done jobs whose
final images the API has not written yet), ``asset:<sha256>`` (uploaded assets).

Leases.  A tile is leased either as a new stream entry (XREADGROUP ``>``) or by
claiming a pending entry whose lease expired or that was re-queued (XCLAIM to the
new consumer, RETRYCOUNT = attempts).  Leases carry their own expiry (``lz``)
because lease lengths are per call and heartbeats extend them; a heartbeat also
resets the entry's idle time (XCLAIM JUSTID), so XPENDING/XAUTOCLAIM views of the
group stay meaningful.  Inside a priority level every pending entry is older than
every undelivered one, so "leasable pending entries first, then new ones" is
exactly the SQLite order (priority desc, job submission order, tile index).

Atomicity.  Each state change is one Lua script (Redis runs it atomically and
writes it to the AOF as one transaction), with Redis' own clock (``TIME``) for
lease expiry, so workers on machines with skewed clocks agree.

Time to live.  Tile records, results and progressive tile states of a finished job
expire after ``redis_ttl`` seconds (default one day): for a done job once the API has
written its final images into its data directory (where it serves them from), for
failed and cancelled jobs from when they end.  A done progressive job can be continued
until then (a continue makes them persistent again while it runs).  Job records, batches and event logs are
kept (they are small) until the job is deleted.

Assets.  ``create_job`` copies every uploaded asset the scene references from the
API's assets folder into Redis (``asset:<sha256>``, refreshed TTL of 30 days), and
a worker's ``lease`` writes missing ones into its own assets folder before it
renders: workers need only the broker URL, never a shared file system.
"""

from __future__ import annotations

import json
import logging
import time
import urllib.parse
import uuid
from typing import Any

import redis as redis_lib
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from ..assetstore import AssetStore, asset_hex
from .base import (JOB_FIELDS, STATUSES, TILE_EVENT_FIELDS, Completion, Event, JobRecord, Lease, NewJob, QueueBackend,
                   QueueFull, QueueUnavailable, TileDone, TileInfo, as_done, in_batch, job_record)

log = logging.getLogger("tessera.queue.redis")

GROUP = "tessera"
ASSET_TTL = 30 * 86400
# Seconds a completion's staged blobs live if its script never runs (a worker dead between the two: complete_many)
STAGE_TTL = 3600
# Tile results read in one MGET (tile_results): a large job's are read in several, none of them a giant reply
RESULTS_PER_READ = 256


class BrokerUnavailable(RuntimeError):
    """The Redis broker cannot be reached (at start-up)."""


def redacted(url: str) -> str:
    """The URL without a password."""
    p = urllib.parse.urlsplit(url)
    if p.password:
        netloc = f"{p.username or ''}:***@{p.hostname}" + (f":{p.port}" if p.port else "")
        p = p._replace(netloc=netloc)
    return urllib.parse.urlunsplit(p)


# --------------------------------------------------------------------------- Lua

_LIB = r"""
local P = ARGV[1]
local TTL = tonumber(ARGV[2])
local MAXA = tonumber(ARGV[3])
local G = 'tessera'

local function now()
  local t = redis.call('TIME')
  return tonumber(t[1]) + tonumber(t[2]) / 1000000
end
local function F(x) return string.format('%.6f', x) end
local function I(x) return string.format('%d', x) end

local function split(m)
  local p = string.find(m, '|', 1, true)
  return string.sub(m, 1, p - 1), string.sub(m, p + 1)
end

local function event(job_id, kind, data, t)
  local seq = redis.call('HINCRBY', P .. 'job:' .. job_id, 'next_event', 1)
  local gid = redis.call('INCR', P .. 'gid')
  redis.call('XADD', P .. 'ev:' .. job_id, I(seq) .. '-0', 'k', kind, 'd', data, 't', F(t), 'g', I(gid))
  redis.call('XADD', P .. 'changes', 'MAXLEN', '~', '100000', I(gid) .. '-0', 'j', job_id)
  return seq
end

local function getx(job_id, idx)
  local raw = redis.call('HGET', P .. 'tiles:' .. job_id, idx)
  if not raw then return nil end
  return cjson.decode(raw)
end
local function putx(job_id, idx, x)
  redis.call('HSET', P .. 'tiles:' .. job_id, idx, cjson.encode(x))
end

local function drop_lease(job_id, idx, x)
  if x.lid then
    redis.call('HDEL', P .. 'lid', x.lid)
    redis.call('HDEL', P .. 'lowner', x.lid)
  end
  x.lid = nil
  x.own = nil
  x.exp = nil
  redis.call('ZREM', P .. 'lz', job_id .. '|' .. idx)
end

-- fn(result key, state key) for every tile of a job with n tiles, and once for the hashes an earlier version kept
-- them in (the layout in the module docstring)
local function each_tile_data(job_id, n, fn)
  for i = 0, n - 1 do fn(P .. 'result:' .. job_id .. ':' .. i, P .. 'state:' .. job_id .. ':' .. i) end
  fn(P .. 'res:' .. job_id, P .. 'st:' .. job_id)
end
local function expire_tile_data(job_id, n, ttl)
  each_tile_data(job_id, n, function(r, s)
    redis.call('EXPIRE', r, ttl)
    redis.call('EXPIRE', s, ttl)
  end)
end

local function finish(job_id, status, err, t)
  local jk = P .. 'job:' .. job_id
  local st = redis.call('HGET', jk, 'status')
  if st ~= 'queued' and st ~= 'running' then return false end
  local h = redis.call('HMGET', jk, 'seq', 'tiles_done', 'tiles_total', 'rays', 'samples', 'priority', 'width', 'height')
  redis.call('HSET', jk, 'status', status, 'finished_at', F(t))
  if err then redis.call('HSET', jk, 'error', err) end
  redis.call('ZREM', P .. 'st:' .. st, job_id)
  redis.call('ZADD', P .. 'st:' .. status, h[1], job_id)
  redis.call('SREM', P .. 'live', job_id)
  redis.call('DECRBY', P .. 'livepx', tonumber(h[7]) * tonumber(h[8]))
  if tonumber(h[2]) < tonumber(h[3]) then
    local qk = P .. 'q:' .. h[6]
    local tk = P .. 'tiles:' .. job_id
    local all = redis.call('HGETALL', tk)
    for i = 1, #all, 2 do
      local x = cjson.decode(all[i + 1])
      if x.s == 'queued' or x.s == 'leased' then
        drop_lease(job_id, all[i], x)
        if x.eid then
          redis.call('XACK', qk, G, x.eid)
          redis.call('XDEL', qk, x.eid)
        end
        redis.call('ZREM', P .. 'ready:' .. h[6], job_id .. '|' .. all[i])
        x.s = 'cancelled'
        redis.call('HSET', tk, all[i], cjson.encode(x))
      end
    end
    redis.call('HSET', jk, 'queued', 0)
  end
  local e = cjson.null
  if err then e = err end
  event(job_id, 'final', cjson.encode({status = status, error = e, tiles_done = tonumber(h[2]),
        tiles_total = tonumber(h[3]), rays = tonumber(h[4]), samples = tonumber(h[5])}), t)
  if status == 'done' then
    redis.call('SADD', P .. 'finalize', job_id)
  elseif TTL > 0 then
    redis.call('EXPIRE', P .. 'tiles:' .. job_id, TTL)
    expire_tile_data(job_id, tonumber(h[3]), TTL)
  end
  return true
end

local function poison(job_id, idx, attempts, why, t)
  finish(job_id, 'failed', 'poison tile ' .. idx .. ': ' .. why .. ' (' .. I(attempts) .. ' attempts)', t)
end

-- the latest worker call written down: t, unless a later one is (calls of several workers race)
local function heard(t)
  local k = P .. 'heard'
  local last = tonumber(redis.call('GET', k) or '')
  if not last or t > last then redis.call('SET', k, F(t)) end
end

-- a worker's lease, lease_more or heartbeat call at t: a silence before it longer than a third
-- (base.SILENCE_SHARE) of its lease does not count against the leases held (base.py, "Outages").  The call is
-- written down only while some tile is leased: with none there is nothing a silence could expire, and the lease
-- that ends it writes the time itself (take).  So the idle workers' polls of an idle service write nothing (with
-- persistence on, each would reach the disk), as in the SQLite store.
local function hear(t, lease_s)
  local last = tonumber(redis.call('GET', P .. 'heard') or '')
  if last then
    local lost = t - last - lease_s / 3
    if lost > 0 then
      local live = redis.call('ZRANGEBYSCORE', P .. 'lz', '(0', '+inf', 'WITHSCORES')
      for i = 1, #live, 2 do redis.call('ZADD', P .. 'lz', F(tonumber(live[i + 1]) + lost), live[i]) end
    end
  end
  if redis.call('ZCOUNT', P .. 'lz', '(0', '+inf') > 0 then heard(t) end  -- (score 0: re-queued, not leased)
end

-- the tile a lease id holds, if the lease is still held (may be expired but not yet taken)
local function held(lid)
  local m = redis.call('HGET', P .. 'lid', lid)
  if not m then return nil end
  local job_id, idx = split(m)
  local x = getx(job_id, idx)
  if not x or x.s ~= 'leased' or x.lid ~= lid then return nil end
  return job_id, idx, x
end

-- lease tile idx of job_id (its record x) to `worker` as lease `lid` until t + lease_s; return the lease
local function take(job_id, idx, x, lid, worker, lease_s, t)
  local jk = P .. 'job:' .. job_id
  if x.s == 'queued' then redis.call('HINCRBY', jk, 'queued', -1) end
  if x.lid then
    redis.call('HDEL', P .. 'lid', x.lid)
    redis.call('HDEL', P .. 'lowner', x.lid)
  end
  x.s = 'leased'
  x.a = x.a + 1
  x.lid = lid
  x.own = worker
  x.exp = t + lease_s
  putx(job_id, idx, x)
  redis.call('ZADD', P .. 'lz', F(x.exp), job_id .. '|' .. idx)
  redis.call('HSET', P .. 'lid', lid, job_id .. '|' .. idx)
  redis.call('HSET', P .. 'lowner', lid, worker)
  heard(t)  -- a tile is leased from now: a silence from here on counts against it (hear)
  local j = redis.call('HMGET', jk, 'status', 'name', 'revision')
  if j[1] == 'queued' then
    redis.call('HSET', jk, 'status', 'running', 'started_at', F(t))
    if redis.call('HEXISTS', jk, 'limit_from') == 0 then redis.call('HSET', jk, 'limit_from', F(t)) end
    local seq = redis.call('HGET', jk, 'seq')
    redis.call('ZREM', P .. 'st:queued', job_id)
    redis.call('ZADD', P .. 'st:running', seq, job_id)
    event(job_id, 'state', '{"status":"running"}', t)
  end
  return {lid, job_id, idx, x.x0, x.y0, x.x1, x.y1, x.a, F(x.exp), j[2] or false, x.p or 0, tonumber(j[3] or '0')}
end

-- the next undelivered stream entry of band b that belongs to a live job (entries of finished jobs ahead of it
-- are consumed and deleted): (job id, tile index, its record) or nil
local function frontier(qk)
  while true do
    local last = nil
    local ok, groups = pcall(redis.call, 'XINFO', 'GROUPS', qk)
    if not ok then return nil end
    for _, g in ipairs(groups) do
      local name, ld = nil, nil
      for k = 1, #g, 2 do
        if g[k] == 'name' then name = g[k + 1] end
        if g[k] == 'last-delivered-id' then ld = g[k + 1] end
      end
      if name == G then last = ld end
    end
    if not last then return nil end
    local peek = redis.call('XRANGE', qk, '(' .. last, '+', 'COUNT', 1)
    if #peek == 0 then return nil end
    local eid, f = peek[1][1], peek[1][2]
    local job_id, idx = f[2], f[4]
    local x = getx(job_id, idx)
    if x and x.s == 'queued' and x.eid == eid and redis.call('SISMEMBER', P .. 'live', job_id) == 1 then
      return job_id, idx, x
    end
    redis.call('XREADGROUP', 'GROUP', G, 'tessera-sweeper', 'COUNT', 1, 'STREAMS', qk, '>')
    redis.call('XACK', qk, G, eid)
    redis.call('XDEL', qk, eid)
  end
end

-- a tile's place in the lease order within its priority: job submission order, then pass, then tile index
-- (seq * 2^24 + pass * 2^16 + index is exact in a double for seq < 2^29, pass < 256, index < 2^16)
local function order(job_id, idx, x)
  local seq = tonumber(redis.call('HGET', P .. 'job:' .. job_id, 'seq'))
  return seq * 16777216 + (x.p or 0) * 65536 + tonumber(idx)
end

-- put a tile that waits for a later pass (it has no stream entry any more) on its priority's ready set
local function ready(job_id, idx, x)
  local prio = redis.call('HGET', P .. 'job:' .. job_id, 'priority')
  redis.call('ZADD', P .. 'ready:' .. prio, order(job_id, idx, x), job_id .. '|' .. idx)
  redis.call('ZADD', P .. 'prios', prio, prio)
end

local function requeue(job_id, idx, x, err)
  drop_lease(job_id, idx, x)
  x.s = 'queued'
  if err then x.e = err end
  putx(job_id, idx, x)
  if x.eid then
    redis.call('ZADD', P .. 'lz', 0, job_id .. '|' .. idx)
  else
    ready(job_id, idx, x)
  end
  redis.call('HINCRBY', P .. 'job:' .. job_id, 'queued', 1)
end
"""

_CREATE = _LIB + r"""
local job_id = ARGV[4]
local jk = P .. 'job:' .. job_id
if redis.call('EXISTS', jk) == 1 then return {'exists'} end
local prio, w, h, ts = ARGV[7], tonumber(ARGV[8]), tonumber(ARGV[9]), ARGV[10]
local max_jobs, max_px = tonumber(ARGV[13]), tonumber(ARGV[14])
local n = redis.call('SCARD', P .. 'live')
local px = tonumber(redis.call('GET', P .. 'livepx') or '0')
if max_jobs > 0 and n + 1 > max_jobs then return {'max_queued_jobs', n} end
if max_px > 0 and px + w * h > max_px then return {'max_queued_pixels', px} end
local t = now()
local seq = redis.call('INCR', P .. 'seq')
local ntiles = (#ARGV - 15) / 5
redis.call('HSET', jk, 'id', job_id, 'status', 'queued', 'priority', prio, 'seq', seq, 'created_at', F(t),
  'width', w, 'height', h, 'tile_size', ts, 'tiles_total', ntiles, 'tiles_done', 0, 'rays', 0, 'samples', 0,
  'scene_json', ARGV[5], 'meta', ARGV[12], 'next_event', 0, 'queued', ntiles, 'max_samples', ARGV[15])
if ARGV[6] ~= '' then redis.call('HSET', jk, 'name', string.sub(ARGV[6], 2)) end
if ARGV[11] ~= '' then
  redis.call('HSET', jk, 'batch_id', ARGV[11])
  redis.call('ZADD', P .. 'batchjobs:' .. ARGV[11], seq, job_id)
end
redis.call('ZADD', P .. 'jobs', seq, job_id)
redis.call('ZADD', P .. 'st:queued', seq, job_id)
redis.call('SADD', P .. 'live', job_id)
redis.call('INCRBY', P .. 'livepx', w * h)
local qk = P .. 'q:' .. prio
if ntiles > 0 then
  if not redis.call('ZSCORE', P .. 'prios', prio) then
    redis.pcall('XGROUP', 'CREATE', qk, G, '0', 'MKSTREAM')
    redis.call('ZADD', P .. 'prios', prio, prio)
  end
  local tk = P .. 'tiles:' .. job_id
  for k = 0, ntiles - 1 do
    local b = 16 + k * 5
    local idx = ARGV[b]
    local eid = redis.call('XADD', qk, '*', 'j', job_id, 'i', idx)
    redis.call('HSET', tk, idx, cjson.encode({s = 'queued', a = 0, x0 = tonumber(ARGV[b + 1]),
      y0 = tonumber(ARGV[b + 2]), x1 = tonumber(ARGV[b + 3]), y1 = tonumber(ARGV[b + 4]), eid = eid}))
  end
end
event(job_id, 'state', cjson.encode({status = 'queued', tiles_total = ntiles}), t)
if ntiles == 0 then finish(job_id, 'done', nil, t) end
return {'ok'}
"""

# Lease up to n more tiles of one job (a worker filling its batch) in one round trip, in the lease order: the
# job's expired leases and re-queued tiles that have attempts left, its tiles waiting for a later pass, and new
# stream entries for as long as the next undelivered entry of its priority band belongs to the job (it is
# peeked at, never taken, when it does not: no other job is touched).  ARGV: job id, worker, lease seconds,
# then n lease ids.
_LEASE_MORE = _LIB + r"""
local job_id, worker, lease_s = ARGV[4], ARGV[5], tonumber(ARGV[6])
local n = #ARGV - 6
local t = now()
hear(t, lease_s)
local jk = P .. 'job:' .. job_id
local j = redis.call('HMGET', jk, 'status', 'priority', 'seq')
if j[1] ~= 'queued' and j[1] ~= 'running' then return {} end
local qk, rk = P .. 'q:' .. j[2], P .. 'ready:' .. j[2]
local base = tonumber(j[3]) * 16777216
local out = {}
local function lid() return ARGV[6 + #out + 1] end
-- the job's expired leases and re-queued first-pass tiles with attempts left, in the lease order
local mine = {}
for _, m in ipairs(redis.call('ZRANGEBYSCORE', P .. 'lz', '-inf', '(' .. F(t))) do
  local jid, idx = split(m)
  if jid == job_id then
    local x = getx(jid, idx)
    if x and (x.s == 'queued' or x.s == 'leased') and x.a < MAXA then
      table.insert(mine, {k = order(jid, idx, x), idx = idx, x = x})
    end
  end
end
table.sort(mine, function(a, b) return a.k < b.k end)
-- its tiles waiting for a later pass
local waiting = redis.call('ZRANGEBYSCORE', rk, base, base + 16777215, 'WITHSCORES', 'LIMIT', 0, n)
local a, w = 1, 1
-- the stream's next new tile (and its place in the order): taking an expired or a waiting tile leaves the stream's
-- undelivered entries as they are, so it is looked up again only after this loop takes it
local fj, fi, fx = frontier(qk)
local fk = fj == job_id and order(fj, fi, fx) or nil
while #out < n do
  local kind, k = nil, nil
  if mine[a] then kind, k = 'lz', mine[a].k end
  if waiting[w] and (not k or tonumber(waiting[w + 1]) < k) then kind, k = 'ready', tonumber(waiting[w + 1]) end
  if fk and (not k or fk < k) then kind = 'new' end
  if kind == 'lz' then
    local e = mine[a]
    a = a + 1
    if e.x.eid then redis.call('XCLAIM', qk, G, worker, 0, e.x.eid, 'RETRYCOUNT', e.x.a + 1, 'JUSTID') end
    table.insert(out, take(job_id, e.idx, e.x, lid(), worker, lease_s, t))
  elseif kind == 'ready' then
    local m = waiting[w]
    w = w + 2
    redis.call('ZREM', rk, m)
    local _, idx = split(m)
    table.insert(out, take(job_id, idx, getx(job_id, idx), lid(), worker, lease_s, t))
  elseif kind == 'new' then
    redis.call('XREADGROUP', 'GROUP', G, worker, 'COUNT', 1, 'STREAMS', qk, '>')
    table.insert(out, take(fj, fi, fx, lid(), worker, lease_s, t))
    fj, fi, fx = frontier(qk)
    fk = fj == job_id and order(fj, fi, fx) or nil
  else
    break
  end
end
return out
"""

_LEASE = _LIB + r"""
local worker, lease_s, lid = ARGV[4], tonumber(ARGV[5]), ARGV[6]
local t = now()
hear(t, lease_s)
local lz = P .. 'lz'
-- expired leases that used every attempt: poison their jobs (the SQLite backend does the same)
local exp = redis.call('ZRANGEBYSCORE', lz, '-inf', '(' .. F(t))
for _, m in ipairs(exp) do
  local job_id, idx = split(m)
  local x = getx(job_id, idx)
  if x and x.s == 'leased' and x.a >= MAXA then
    poison(job_id, idx, x.a, 'lease expired, last error: ' .. (x.e or 'worker lost'), t)
  end
end
-- the best expired lease or re-queued first-pass tile (lz): highest priority, then the lease order
local best = nil
exp = redis.call('ZRANGEBYSCORE', lz, '-inf', '(' .. F(t))
for _, m in ipairs(exp) do
  local job_id, idx = split(m)
  local x = getx(job_id, idx)
  if not x or (x.s ~= 'leased' and x.s ~= 'queued') then
    redis.call('ZREM', lz, m)
  else
    local p = tonumber(redis.call('HGET', P .. 'job:' .. job_id, 'priority'))
    local k = order(job_id, idx, x)
    if not best or p > best.p or (p == best.p and k < best.k) then
      best = {p = p, k = k, job = job_id, idx = idx, x = x}
    end
  end
end

local function take_best(b)
  if best.x.eid then
    redis.call('XCLAIM', P .. 'q:' .. b, G, worker, 0, best.x.eid, 'RETRYCOUNT', best.x.a + 1, 'JUSTID')
  end
  return take(best.job, best.idx, best.x, lid, worker, lease_s, t)
end

-- in each priority band, highest first, the first in the lease order of: the best above, the head of the band's
-- ready set (tiles waiting for a later pass), and the band's next new stream entry (tiles' first passes)
local bands = redis.call('ZREVRANGE', P .. 'prios', 0, -1)
for _, b in ipairs(bands) do
  local p = tonumber(b)
  if best and best.p > p then return take_best(I(best.p)) end
  local qk, rk = P .. 'q:' .. b, P .. 'ready:' .. b
  local kind, k = nil, nil
  if best and best.p == p then kind, k = 'lz', best.k end
  local r = redis.call('ZRANGE', rk, 0, 0, 'WITHSCORES')
  if #r > 0 and (not k or tonumber(r[2]) < k) then kind, k = 'ready', tonumber(r[2]) end
  local fj, fi, fx = frontier(qk)
  if fj and (not k or order(fj, fi, fx) < k) then kind = 'new' end
  if kind == 'lz' then return take_best(b) end
  if kind == 'ready' then
    redis.call('ZREM', rk, r[1])
    local job_id, idx = split(r[1])
    return take(job_id, idx, getx(job_id, idx), lid, worker, lease_s, t)
  end
  if kind == 'new' then
    redis.call('XREADGROUP', 'GROUP', G, worker, 'COUNT', 1, 'STREAMS', qk, '>')
    return take(fj, fi, fx, lid, worker, lease_s, t)
  end
  if redis.call('XLEN', qk) == 0 and redis.call('ZCARD', rk) == 0 then redis.call('ZREM', P .. 'prios', b) end
end
if best then return take_best(I(best.p)) end
return false
"""

_HEARTBEAT = _LIB + r"""
local t = now()
hear(t, tonumber(ARGV[5]))
local job_id, idx, x = held(ARGV[4])
if not job_id then return 0 end
x.exp = t + tonumber(ARGV[5])
putx(job_id, idx, x)
redis.call('ZADD', P .. 'lz', F(x.exp), job_id .. '|' .. idx)
if x.eid then  -- a first pass: its stream entry's idle time restarts too
  local p = redis.call('HGET', P .. 'job:' .. job_id, 'priority')
  redis.call('XCLAIM', P .. 'q:' .. p, G, x.own, 0, x.eid, 'JUSTID')
end
return 1
"""

_COMPLETE = _LIB + r"""
-- ARGV[5] / ARGV[10]: '1' where the completion staged its result / its state (complete_many)
local stage = P .. 'stage:' .. ARGV[4]
local job_id, idx, x = held(ARGV[4])
if not job_id then
  redis.call('DEL', stage .. ':r', stage .. ':s')  -- the lease is lost: what it staged is refused
  return {0, 0}
end
local staged = ARGV[10] == '1'
if redis.call('EXISTS', stage .. ':r') == 0 or (staged and redis.call('EXISTS', stage .. ':s') == 0) then
  return redis.error_reply('the completion of ' .. job_id .. '/' .. idx .. ' found nothing staged')
end
local t = now()
local rays, samples = tonumber(ARGV[6]), tonumber(ARGV[7])
local more = ARGV[9] == '1'
local jk = P .. 'job:' .. job_id
-- what a continue leaves the tile done at (base.py, "Passes"): only a pass that wants no more says it.  Kept as
-- the client's decimal string, not a Lua number: cjson writes numbers to 14 digits, and the continue compares
-- the exact double with its target as the other backends do
x.st = nil
if not more and ARGV[11] ~= '' then x.st = ARGV[11] end
-- into place (the staged keys' safety TTL moves with them: PERSIST)
local rk = P .. 'result:' .. job_id .. ':' .. idx
redis.call('RENAME', stage .. ':r', rk)
redis.call('PERSIST', rk)
if staged then
  local sk = P .. 'state:' .. job_id .. ':' .. idx
  redis.call('RENAME', stage .. ':s', sk)
  redis.call('PERSIST', sk)
end
drop_lease(job_id, idx, x)
x.e = nil
x.r = 1
local done_pass, attempts = x.p or 0, x.a
local p = redis.call('HGET', jk, 'priority')
if x.eid then  -- the first pass: its stream entry is done with
  redis.call('XACK', P .. 'q:' .. p, G, x.eid)
  redis.call('XDEL', P .. 'q:' .. p, x.eid)
  x.eid = nil
end
local jr = redis.call('HINCRBY', jk, 'rays', rays)
local js = redis.call('HINCRBY', jk, 'samples', samples)
local h = redis.call('HMGET', jk, 'tiles_total', 'started_at', 'meta', 'stop_pass', 'limit_from', 'passes',
  'max_samples')
if tonumber(h[6] or '0') < done_pass + 1 then redis.call('HSET', jk, 'passes', done_pass + 1) end
local total = tonumber(h[1])
local started = tonumber(h[2] or F(t))
local stop = h[4] and tonumber(h[4]) or nil
local limit = cjson.decode(h[3] or '{}')['time_limit']
local dropped = 0
putx(job_id, idx, x)
if limit and limit ~= cjson.null and not stop and t - tonumber(h[5] or h[2] or F(t)) >= tonumber(limit) then
  -- the time is up: no refinement pass starts any more (base.py, "Passes"); tiles waiting for one keep what
  -- they have
  stop = 0
  local all = redis.call('HGETALL', P .. 'tiles:' .. job_id)
  redis.call('HSET', jk, 'stop_pass', stop)
  for i = 1, #all, 2 do
    local y = cjson.decode(all[i + 1])
    if y.s == 'queued' and (y.p or 0) > stop then
      redis.call('ZREM', P .. 'ready:' .. p, job_id .. '|' .. all[i])
      redis.call('HINCRBY', jk, 'queued', -1)
      y.s = 'done'
      y.p = y.p - 1
      redis.call('HSET', P .. 'tiles:' .. job_id, all[i], cjson.encode(y))
      dropped = dropped + 1
    end
  end
end
local again = more and (not stop or done_pass < stop)
if again then  -- its next pass, with fresh attempts
  x.s = 'queued'
  x.p = done_pass + 1
  x.a = 0
  putx(job_id, idx, x)
  ready(job_id, idx, x)
  redis.call('HINCRBY', jk, 'queued', 1)
else
  x.s = 'done'
  putx(job_id, idx, x)
  dropped = dropped + 1
end
local done = redis.call('HINCRBY', jk, 'tiles_done', dropped)
redis.call('ZADD', P .. 'donet', F(t), job_id .. '|' .. idx)
redis.call('ZREMRANGEBYSCORE', P .. 'donet', '-inf', F(t - 3600))
-- base.TileEvent.data's JSON: its TILE_EVENT_FIELDS in their order (the format is made from them, _tile_event_format)
local data = string.format('__TILE_EVENT_FORMAT__',
  tonumber(idx), x.x0, x.y0, x.x1, x.y1, attempts, rays, samples, done, total, jr, js, t - started, done_pass,
  again and 'true' or 'false', tonumber(h[7] or '0'))
if ARGV[8] ~= '' then data = data .. ',' .. ARGV[8] end
event(job_id, 'tile', data .. '}', t)
local finished = 0
if done >= total then
  finish(job_id, 'done', nil, t)
  finished = 1
end
return {1, finished}
"""



def _tile_event_format() -> str:
    # the Lua format of a tile event's JSON up to the worker's data: every field an integer but elapsed (seconds,
    # to 0.1 ms as base.TileEvent.data rounds it) and more (true / false)
    spec = {"elapsed": "%.4f", "more": "%s"}
    return "{" + ",".join(f'"{k}":{spec.get(k, "%d")}' for k in TILE_EVENT_FIELDS)


_COMPLETE = _COMPLETE.replace("__TILE_EVENT_FORMAT__", _tile_event_format())

_FAIL = _LIB + r"""
local job_id, idx, x = held(ARGV[4])
if not job_id then return 0 end
if x.a >= MAXA then
  x.e = ARGV[5]
  putx(job_id, idx, x)
  poison(job_id, idx, x.a, 'failed: ' .. ARGV[5], now())
else
  requeue(job_id, idx, x, ARGV[5])
end
return 1
"""

_RELEASE = _LIB + r"""
local job_id, idx, x = held(ARGV[4])
if not job_id then return 0 end
x.a = math.max(x.a - 1, 0)
requeue(job_id, idx, x, nil)
return 1
"""

_RELEASE_WORKER = _LIB + r"""
local worker, reason = ARGV[4], ARGV[5]
local t = now()
local owners = redis.call('HGETALL', P .. 'lowner')
local mine = {}
for i = 1, #owners, 2 do
  if owners[i + 1] == worker then
    local job_id, idx, x = held(owners[i])
    if job_id then table.insert(mine, owners[i]) end
  end
end
for _, lid in ipairs(mine) do
  local job_id, idx, x = held(lid)
  if job_id then
    if x.a >= MAXA then
      poison(job_id, idx, x.a, reason, t)
    else
      requeue(job_id, idx, x, reason)
    end
  end
end
return #mine
"""

_FINISH = _LIB + r"""
local st, err = ARGV[5], nil
if ARGV[6] ~= '' then err = string.sub(ARGV[6], 2) end
if finish(ARGV[4], st, err, now()) then return 1 end
return 0
"""

# Re-queue the tiles of a done job of passes for their next pass: ARGV job id, scene JSON, meta JSON, max live jobs,
# the new max_samples ('' keeps it), the target the tiles settled at it stay done at ('' re-queues every tile).
_CONTINUE = _LIB + r"""
local job_id = ARGV[4]
local jk = P .. 'job:' .. job_id
local h = redis.call('HMGET', jk, 'status', 'meta', 'seq', 'width', 'height', 'tiles_total')
if h[1] ~= 'done' or not cjson.decode(h[2] or '{}')['passes'] then return {'not'} end
local tk = P .. 'tiles:' .. job_id
local ntiles = tonumber(h[6])
if redis.call('HLEN', tk) < ntiles then return {'gone'} end
local old = P .. 'st:' .. job_id  -- (an earlier version's states: module docstring)
for i = 0, ntiles - 1 do
  if redis.call('EXISTS', P .. 'state:' .. job_id .. ':' .. i) == 0 and redis.call('HEXISTS', old, i) == 0 then
    return {'gone'}
  end
end
local max_jobs = tonumber(ARGV[7])
local n = redis.call('SCARD', P .. 'live')
if max_jobs > 0 and n + 1 > max_jobs then return {'max_queued_jobs', n} end
local t = now()
redis.call('PERSIST', tk)
each_tile_data(job_id, ntiles, function(r, s)
  redis.call('PERSIST', r)
  redis.call('PERSIST', s)
end)
redis.call('SREM', P .. 'finalize', job_id)
local rev = redis.call('HINCRBY', jk, 'revision', 1)
redis.call('HSET', jk, 'status', 'running', 'scene_json', ARGV[5], 'meta', ARGV[6], 'tiles_done', 0,
  'limit_from', F(t), 'queued', 0)
if ARGV[8] ~= '' then redis.call('HSET', jk, 'max_samples', ARGV[8]) end
redis.call('HDEL', jk, 'finished_at', 'stop_pass', 'error')
redis.call('ZREM', P .. 'st:done', job_id)
redis.call('ZADD', P .. 'st:running', h[3], job_id)
redis.call('SADD', P .. 'live', job_id)
redis.call('INCRBY', P .. 'livepx', tonumber(h[4]) * tonumber(h[5]))
local target = tonumber(ARGV[9])
local all = redis.call('HGETALL', tk)
local kept, queued = 0, 0
for i = 1, #all, 2 do
  local x = cjson.decode(all[i + 1])
  if target and x.st and tonumber(x.st) <= target then
    kept = kept + 1  -- settled at the new target: its pass would trace nothing, so it stays done as it is
  else
    x.s = 'queued'
    x.p = (x.p or 0) + 1
    x.a = 0
    redis.call('HSET', tk, all[i], cjson.encode(x))
    ready(job_id, all[i], x)
    queued = queued + 1
  end
end
redis.call('HSET', jk, 'tiles_done', kept, 'queued', queued)
event(job_id, 'state', string.format('{"status":"running","revision":%d}', rev), t)
if queued == 0 then finish(job_id, 'done', nil, t) end  -- every tile settled at the new target: done as it is
return {'ok'}
"""

_DELETE = _LIB + r"""
local job_id = ARGV[4]
local jk = P .. 'job:' .. job_id
local h = redis.call('HMGET', jk, 'status', 'batch_id', 'tiles_total')
if not h[1] or (h[1] ~= 'done' and h[1] ~= 'failed' and h[1] ~= 'cancelled') then return 0 end
for i = 0, tonumber(h[3]) - 1 do redis.call('ZREM', P .. 'donet', job_id .. '|' .. i) end
local jh = redis.call('HMGET', jk, 'priority', 'seq')
local base = tonumber(jh[2]) * 16777216
redis.call('ZREMRANGEBYSCORE', P .. 'ready:' .. jh[1], base, base + 16777215)
each_tile_data(job_id, tonumber(h[3]), function(r, s) redis.call('DEL', r, s) end)
redis.call('DEL', jk, P .. 'tiles:' .. job_id, P .. 'ev:' .. job_id)
redis.call('ZREM', P .. 'jobs', job_id)
redis.call('ZREM', P .. 'st:' .. h[1], job_id)
redis.call('SREM', P .. 'finalize', job_id)
if h[2] then redis.call('ZREM', P .. 'batchjobs:' .. h[2], job_id) end
return 1
"""

_FINALIZED = _LIB + r"""
local job_id = ARGV[4]
redis.call('SREM', P .. 'finalize', job_id)
if TTL > 0 then
  -- the tile states expire with the tile records: a continue needs both, so neither outlives the other
  redis.call('EXPIRE', P .. 'tiles:' .. job_id, TTL)
  expire_tile_data(job_id, tonumber(redis.call('HGET', P .. 'job:' .. job_id, 'tiles_total') or '0'), TTL)
end
return 1
"""


# --------------------------------------------------------------------------- the backend

_JOB_FIELDS = JOB_FIELDS  # a job hash's fields that make its JobRecord (service/queue/base.py)


def _s(v: bytes | None) -> str | None:
    return None if v is None else v.decode()


def _job(vals: list) -> JobRecord | None:
    return job_record(vals)


def _exact(v: float | None) -> str:
    # a float as a Lua script's argument: the shortest decimal that reads back as the same double (Lua's tonumber
    # reads it exactly); '' for None
    return "" if v is None else repr(float(v))


class BrokerAssetStore(AssetStore):
    """Assets carried through the broker: the API publishes a job's assets into Redis (kept ASSET_TTL seconds
    after last use), a worker on another machine fetches them into its own data directory."""

    def __init__(self, assets_dir, queue: "RedisQueue"):
        super().__init__(assets_dir)
        self.queue = queue

    def publish(self, asset_ids) -> None:
        r, k = self.queue.r, self.queue._k
        for aid in set(asset_ids):
            hexd, p = asset_hex(aid), self.path(aid)
            if hexd is None:
                continue
            if p is not None and not r.expire(k("asset", hexd), ASSET_TTL):
                r.set(k("asset", hexd), p.read_bytes(), ex=ASSET_TTL, nx=True)
            elif p is None:
                r.expire(k("asset", hexd), ASSET_TTL)

    def fetch(self, asset_ids) -> list[str]:
        missing = []
        for aid in set(asset_ids):
            hexd = asset_hex(aid)
            if hexd is None or self.path(aid) is not None:
                continue
            data = self.queue.r.get(self.queue._k("asset", hexd))
            if data is None:
                log.warning("asset %s is not in the broker", aid)
                missing.append(aid)
                continue
            self._write(hexd, data)
        return missing


class RedisQueue(QueueBackend):
    """The queue in a Redis server (Streams + consumer groups); see the module docstring."""

    shared = True  # workers may be on other machines: final images are written by the API, not by workers
    backend_errors = (redis_lib.ConnectionError, redis_lib.TimeoutError, redis_lib.ResponseError)

    def storage_error(self, exc: BaseException):
        if isinstance(exc, redis_lib.ResponseError):
            if "OOM" in str(exc) or "MISCONF" in str(exc):  # maxmemory reached / cannot persist (disk full)
                return QueueUnavailable(f"the Redis broker cannot store more ({exc})", full=True)
            return None  # a script or command error: a bug, not an outage
        return QueueUnavailable(f"the Redis broker at {redacted(self.url)} is unreachable ({exc})")

    def __init__(self, url: str, *, max_attempts: int = 3, ttl: int = 86400, connect_timeout: float = 5.0,
                 prefix: str | None = None):
        self.url = url
        parts = urllib.parse.urlsplit(url)
        query = urllib.parse.parse_qsl(parts.query)
        pfx = [v for k, v in query if k == "prefix"]
        rest = urllib.parse.urlencode([(k, v) for k, v in query if k != "prefix"])
        self.prefix = (prefix or (pfx[0] if pfx else "tessera")).rstrip(":") + ":"
        self.max_attempts = max_attempts
        self.ttl = int(ttl)
        self._next_prune = time.monotonic() + 60
        retry = Retry(ExponentialBackoff(cap=2.0, base=0.1), retries=6)
        self._plain_url = urllib.parse.urlunsplit(parts._replace(query=rest))
        self._wait(connect_timeout)
        self.r = redis_lib.Redis.from_url(
            self._plain_url, socket_connect_timeout=2.0, socket_timeout=15.0,
            retry=retry, retry_on_error=[redis_lib.ConnectionError, redis_lib.TimeoutError],
            health_check_interval=15)
        reg = self.r.register_script
        self._create, self._lease, self._hb = reg(_CREATE), reg(_LEASE), reg(_HEARTBEAT)
        self._lease_more = reg(_LEASE_MORE)
        self._complete, self._fail, self._release = reg(_COMPLETE), reg(_FAIL), reg(_RELEASE)
        self._release_worker, self._finish, self._delete = reg(_RELEASE_WORKER), reg(_FINISH), reg(_DELETE)
        self._continue = reg(_CONTINUE)
        self._finalized = reg(_FINALIZED)

    def _wait(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                probe = redis_lib.Redis.from_url(self._plain_url, socket_connect_timeout=1.0, socket_timeout=2.0,
                                                 retry=Retry(ExponentialBackoff(), 0))
                try:
                    probe.ping()
                finally:
                    probe.close()
                return
            except (redis_lib.ConnectionError, redis_lib.TimeoutError, OSError) as exc:
                if time.monotonic() >= deadline:
                    raise BrokerUnavailable(f"cannot reach the Redis broker at {redacted(self.url)} "
                                            f"(tried for {timeout:g}s): {exc}") from None
                time.sleep(0.2)
            except redis_lib.RedisError as exc:  # e.g. wrong password
                raise BrokerUnavailable(f"the Redis broker at {redacted(self.url)} refused us: {exc}") from None

    def _k(self, *parts: str) -> str:
        return self.prefix + ":".join(parts)

    def _args(self, *more) -> list:
        return [self.prefix, self.ttl, self.max_attempts, *more]

    def close(self) -> None:
        self.r.close()

    def doorbell(self, role: str | None = None):
        from ..doorbell import RedisDoorbell

        return RedisDoorbell(self.r, self.prefix, role)

    # ------------------------------------------------------------ assets
    def asset_store(self, assets_dir):
        return BrokerAssetStore(assets_dir, self)

    # ------------------------------------------------------------ jobs
    def create_job(self, job_id: str, job: NewJob, limits=None) -> JobRecord:
        limits = limits or {}
        res = self._create(args=self._create_args(job_id, job, limits))
        kind = res[0].decode()
        if kind == "max_queued_jobs":
            raise QueueFull("max_queued_jobs", f"the queue is full: {res[1]} jobs queued or running "
                            f"(limit max_queued_jobs={limits['max_queued_jobs']}); retry later")
        if kind == "max_queued_pixels":
            raise QueueFull("max_queued_pixels", f"the queue is full: {res[1]} pixels queued or running, this job "
                            f"adds {job.pixels} (limit max_queued_pixels={limits['max_queued_pixels']}); retry later")
        return self.get_job(job_id)

    def _create_args(self, job_id: str, job: NewJob, limits: dict[str, int]) -> list:
        # the _CREATE script's ARGV after the common ones, in its order (the job's fields, the limits, the tiles)
        flat: list = []
        for d in job.tiles:
            flat += [d["index"], d["x0"], d["y0"], d["x1"], d["y1"]]
        return self._args(job_id, job.scene_json, "" if job.name is None else "=" + job.name, int(job.priority),
                          job.width, job.height, job.tile_size, job.batch_id or "", json.dumps(job.meta or {}),
                          limits.get("max_queued_jobs", 0), limits.get("max_queued_pixels", 0), int(job.max_samples),
                          *flat)

    def create_batch_jobs(self, batch_id, jobs, meta=None, limits=None) -> list[str]:
        """All jobs and the batch in one MULTI/EXEC, after checking the limits under WATCH (retried if another
        client changed the live jobs meanwhile): all or nothing, and no one sees part of the batch."""
        limits = limits or {}
        ids = [job_id for job_id, _ in jobs]
        pixels = sum(job.pixels for _, job in jobs)
        live_key, px_key = self._k("live"), self._k("livepx")
        with self.r.pipeline(transaction=True) as pipe:
            for _ in range(50):
                try:
                    pipe.watch(live_key, px_key)
                    n, px = int(pipe.scard(live_key)), int(pipe.get(px_key) or 0)
                    if "max_queued_jobs" in limits and n + len(jobs) > limits["max_queued_jobs"]:
                        raise QueueFull("max_queued_jobs", f"the queue is full: {n} jobs queued or running, the batch "
                                        f"adds {len(jobs)} (limit max_queued_jobs={limits['max_queued_jobs']}); "
                                        "retry later")
                    if "max_queued_pixels" in limits and px + pixels > limits["max_queued_pixels"]:
                        raise QueueFull("max_queued_pixels", f"the queue is full: {px} pixels queued or running, this "
                                        f"batch adds {pixels} (limit max_queued_pixels={limits['max_queued_pixels']});"
                                        " retry later")
                    pipe.multi()
                    for job_id, job in in_batch(batch_id, jobs):
                        self._create(args=self._create_args(job_id, job, {}), client=pipe)
                    pipe.hset(self._k("batch", batch_id), mapping={
                        "created_at": repr(time.time()), "job_ids": json.dumps(ids), "meta": json.dumps(meta or {})})
                    pipe.execute()
                    return ids
                except redis_lib.WatchError:
                    continue
        raise QueueUnavailable("the queue changed too often while adding the batch; retry later")

    def get_job(self, job_id: str) -> JobRecord | None:
        return _job(self.r.hmget(self._k("job", job_id), _JOB_FIELDS))

    def get_scene_json(self, job_id: str) -> str | None:
        return _s(self.r.hget(self._k("job", job_id), "scene_json"))

    def _jobs(self, ids: list) -> list[JobRecord]:
        pipe = self.r.pipeline(transaction=False)
        for i in ids:
            pipe.hmget(self._k("job", i.decode() if isinstance(i, bytes) else i), _JOB_FIELDS)
        return [j for j in (_job(v) for v in pipe.execute()) if j is not None]

    def list_jobs(self, status=None, batch_id=None, limit=50, offset=0):
        if status and batch_id:
            jobs = [j for j in self._jobs(self.r.zrevrange(self._k("batchjobs", batch_id), 0, -1)) if j.status == status]
            return jobs[offset:offset + limit], len(jobs)
        key = (self._k("st", status) if status else self._k("batchjobs", batch_id) if batch_id else self._k("jobs"))
        ids = self.r.zrevrange(key, offset, offset + limit - 1) if limit > 0 else []
        return self._jobs(ids), int(self.r.zcard(key))

    def cancel_job(self, job_id: str) -> JobRecord | None:
        self._finish(args=self._args(job_id, "cancelled", ""))
        return self.get_job(job_id)

    def fail_job(self, job_id: str, error: str) -> None:
        self._finish(args=self._args(job_id, "failed", "=" + error))

    def delete_job(self, job_id: str) -> bool:
        return bool(self._delete(args=self._args(job_id)))

    def set_job_meta(self, job_id: str, key: str, value: Any) -> None:
        jk = self._k("job", job_id)
        with self.r.pipeline() as pipe:
            while True:
                try:
                    pipe.watch(jk)
                    raw = pipe.hget(jk, "meta")
                    if raw is None:
                        pipe.reset()
                        return
                    meta = json.loads(raw)
                    meta[key] = value
                    pipe.multi()
                    pipe.hset(jk, "meta", json.dumps(meta))
                    pipe.execute()
                    return
                except redis_lib.WatchError:
                    continue

    def status_counts(self) -> dict[str, int]:
        pipe = self.r.pipeline(transaction=False)
        for s in STATUSES:
            pipe.zcard(self._k("st", s))
        return {s: int(n) for s, n in zip(STATUSES, pipe.execute()) if n}

    def tiles_done_since(self, t: float) -> int:
        return int(self.r.zcount(self._k("donet"), t, "+inf"))

    def queued_tiles(self) -> int:
        live = list(self.r.smembers(self._k("live")))
        pipe = self.r.pipeline(transaction=False)
        for j in live:
            pipe.hget(self._k("job", j.decode()), "queued")
        queued = sum(int(v or 0) for v in pipe.execute()) if live else 0
        sec, usec = self.r.time()
        return queued + int(self.r.zcount(self._k("lz"), "(0", f"({sec + usec / 1e6:.6f}"))

    # ------------------------------------------------------------ tiles
    def prune_consumers(self, idle_seconds: float = 3600) -> int:
        """Forget consumers (worker ids) of the tile streams that hold no pending entry and were idle this long."""
        n = 0
        for band in self.r.zrange(self._k("prios"), 0, -1):
            key = self._k("q", band.decode())
            try:
                consumers = self.r.xinfo_consumers(key, GROUP)
            except redis_lib.ResponseError:
                continue
            for c in consumers:
                if int(c["pending"]) == 0 and int(c["idle"]) > idle_seconds * 1000:
                    n += int(self.r.xgroup_delconsumer(key, GROUP, c["name"]) == 0)
        return n

    def lease(self, worker_id: str, lease_seconds: float) -> Lease | None:
        if time.monotonic() > self._next_prune:
            self._next_prune = time.monotonic() + 600
            try:
                self.prune_consumers()
            except redis_lib.RedisError:
                log.exception("pruning stream consumers")
        r = self._lease(args=self._args(worker_id, float(lease_seconds), uuid.uuid4().hex))
        return self._as_lease(r) if r else None

    def lease_more(self, worker_id: str, lease_seconds: float, job_id: str, n: int) -> list[Lease]:
        if n <= 0:
            return []
        rows = self._lease_more(args=self._args(job_id, worker_id, float(lease_seconds),
                                                *(uuid.uuid4().hex for _ in range(int(n)))))
        return [self._as_lease(r) for r in rows]

    def _as_lease(self, r) -> Lease:
        lid, job_id, idx, x0, y0, x1, y1, attempts, exp, name, pass_no, revision = r
        return Lease(lid.decode(), job_id.decode(), int(idx), int(x0), int(y0), int(x1), int(y1), int(attempts),
                     float(exp), name.decode() if name else None, self.get_scene_json, pass_no=int(pass_no),
                     revision=int(revision), read_state=self.tile_state)

    def heartbeat(self, lease_id: str, lease_seconds: float) -> bool:
        return bool(self._hb(args=self._args(lease_id, float(lease_seconds))))

    def heartbeat_many(self, lease_ids: list[str], lease_seconds: float) -> list[bool]:
        pipe = self.r.pipeline(transaction=False)
        for i in lease_ids:
            self._hb(args=self._args(i, float(lease_seconds)), client=pipe)
        return [bool(x) for x in pipe.execute()]

    def _complete_args(self, it: TileDone) -> list:
        extra = json.dumps(it.data, separators=(",", ":"))[1:-1] if it.data else ""
        return self._args(it.lease_id, "1", int(it.rays), int(it.samples), extra, "1" if it.more else "0",
                          "" if it.state is None else "1", _exact(it.settled))

    def complete(self, lease_id: str, result: bytes, *, rays: int, samples: int, data: dict | None = None,
                 state: bytes | None = None, more: bool = False, settled: float | None = None) -> Completion:
        return self.complete_many([TileDone(lease_id, result, rays, samples, data, state, more, settled)])[0]

    def complete_many(self, items: list) -> list[Completion]:
        # Each tile's result and state are SET under its lease's stage keys, then its completion script moves them
        # into place (RENAME) if the lease still holds: their bytes never pass through Lua (module docstring, the
        # layout).  One round trip (and one AOF fsync) for the batch.
        pipe = self.r.pipeline(transaction=False)
        scripts = []  # the place of each completion script's reply among the pipeline's
        for it in map(as_done, items):
            stage = self._k("stage", it.lease_id)
            pipe.set(stage + ":r", it.result, ex=STAGE_TTL)
            if it.state is not None:
                pipe.set(stage + ":s", it.state, ex=STAGE_TTL)
            self._complete(args=self._complete_args(it), client=pipe)
            scripts.append(len(pipe) - 1)
        replies = pipe.execute()
        return [Completion(bool(replies[i][0]), bool(replies[i][1])) for i in scripts]

    def continue_job(self, job_id, scene_json, meta, limits=None, max_samples=None, target=None):
        limits = limits or {}
        res = self._continue(args=self._args(job_id, scene_json, json.dumps(meta), int(limits.get("max_queued_jobs", 0)),
                                             "" if max_samples is None else int(max_samples), _exact(target)))
        kind = res[0].decode()
        if kind == "max_queued_jobs":
            raise QueueFull("max_queued_jobs", f"the queue is full: {res[1]} jobs queued or running "
                            f"(limit max_queued_jobs={limits['max_queued_jobs']}); retry later")
        if kind != "ok":  # not a done job of passes, or its tiles' states expired with the broker's TTL
            return None
        return self.get_job(job_id)

    def _tile_blob(self, kind: str, earlier: str, job_id: str, index: int) -> bytes | None:
        # a tile's blob of `kind` (result, state), or where an earlier version kept it (hash `earlier`: the layout)
        blob = self.r.get(self._k(kind, job_id, str(int(index))))
        return self.r.hget(self._k(earlier, job_id), index) if blob is None else blob

    def tile_state(self, job_id: str, index: int) -> bytes | None:
        return self._tile_blob("state", "st", job_id, index)

    def fail(self, lease_id: str, error: str) -> None:
        self._fail(args=self._args(lease_id, error))

    def release(self, lease_id: str) -> None:
        self._release(args=self._args(lease_id))

    def release_worker(self, worker_id: str, reason: str = "worker died") -> int:
        return int(self._release_worker(args=self._args(worker_id, reason)))

    def lease_owners(self) -> list[str]:
        return sorted({v.decode() for v in self.r.hvals(self._k("lowner"))})

    def tiles(self, job_id: str) -> list[TileInfo]:
        out = []
        for idx, raw in self.r.hgetall(self._k("tiles", job_id)).items():
            x = json.loads(raw)
            passes = (x.get("p", 0) + (x["s"] == "done")) if x.get("r") else 0
            out.append(TileInfo(int(idx), x["s"], x["a"], x["x0"], x["y0"], x["x1"], x["y1"], x.get("e"), passes))
        return sorted(out, key=lambda t: t.index)

    def tile_results(self, job_id: str) -> list[tuple[int, bytes]]:
        n = int(self.r.hget(self._k("job", job_id), "tiles_total") or 0)
        # (with the results an earlier version kept in one hash: module docstring)
        out = {int(i): bytes(d) for i, d in self.r.hgetall(self._k("res", job_id)).items()}
        for start in range(0, n, RESULTS_PER_READ):
            keys = [self._k("result", job_id, str(i)) for i in range(start, min(n, start + RESULTS_PER_READ))]
            out.update((start + k, bytes(d)) for k, d in enumerate(self.r.mget(keys)) if d is not None)
        return sorted(out.items())

    def tile_result(self, job_id: str, index: int) -> bytes | None:
        return self._tile_blob("result", "res", job_id, index)

    # ------------------------------------------------------------ events
    def events(self, job_id: str, after_seq: int = 0, limit: int = 100) -> list[Event]:
        rows = self.r.xrange(self._k("ev", job_id), f"{int(after_seq) + 1}-0", "+", count=limit)
        out = []
        for eid, f in rows:
            out.append(Event(job_id, int(eid.split(b"-")[0]), f[b"k"].decode(), json.loads(f[b"d"]), float(f[b"t"]),
                             int(f[b"g"])))
        return out

    def last_gid(self) -> int:
        return int(self.r.get(self._k("gid")) or 0)

    def changed_jobs(self, after_gid: int, limit: int = 1000) -> tuple[list[str], int]:
        rows = self.r.xrange(self._k("changes"), f"{int(after_gid) + 1}-0", "+", count=limit)
        if not rows:
            return [], after_gid
        return sorted({f[b"j"].decode() for _, f in rows}), int(rows[-1][0].split(b"-")[0])

    # ------------------------------------------------------------ batches
    def create_batch(self, batch_id: str, job_ids: list[str], meta: dict | None = None) -> None:
        self.r.hset(self._k("batch", batch_id), mapping={"created_at": repr(time.time()), "job_ids": json.dumps(job_ids),
                                                          "meta": json.dumps(meta or {})})

    def get_batch(self, batch_id: str) -> dict | None:
        h = self.r.hgetall(self._k("batch", batch_id))
        if not h:
            return None
        return {"id": batch_id, "created_at": float(h[b"created_at"]), "job_ids": json.loads(h[b"job_ids"]),
                "meta": json.loads(h[b"meta"])}

    # ------------------------------------------------------------ final images (API side)
    def pending_finals(self) -> list[str]:
        """Done jobs whose final images no API has written yet."""
        return sorted(m.decode() for m in self.r.smembers(self._k("finalize")))

    def finalized(self, job_id: str) -> None:
        """The final images of `job_id` are written: its tile records and results may now expire."""
        self._finalized(args=self._args(job_id))
