#!/usr/bin/env node
// A client of the ActiveNav protocol in a second language, written from PROTOCOL.md alone: it plays rounds
// with the network driving (frames from the simulator, actions from the prediction server) and prints one
// line per round and, last, one JSON object. Node.js >= 18, no packages: the msgpack subset the protocol
// uses is below.
//
//   node examples/node_client.js SIM_HOST:PORT PREDICTOR_HOST:PORT [--task reach_flag] [--seed 1000000]
//                                [--rounds 3]
//
// Over TLS where $ACTIVENAV_TLS_CA names the CA that signed the servers' certificates ($ACTIVENAV_TLS=1: the
// system's CAs), and with $ACTIVENAV_ACCESS_TOKEN in every hello where it is set (PROTOCOL.md, "Security").

"use strict";
const fs = require("fs");
const net = require("net");
const tls = require("tls");

const CA = process.env.ACTIVENAV_TLS_CA;
const TLS = Boolean(CA) || ["1", "true", "yes"].includes(process.env.ACTIVENAV_TLS || "");
const TOKEN = process.env.ACTIVENAV_ACCESS_TOKEN;

// ---- msgpack: nil, bool, int (64-bit, BigInt past 2^53), float64, str, bin, array, map -----------------
function encode(value) {
  const parts = [];
  const push = (bytes) => parts.push(Buffer.from(bytes));
  const write = (v) => {
    if (v === null || v === undefined) push([0xc0]);
    else if (v === false) push([0xc2]);
    else if (v === true) push([0xc3]);
    else if (typeof v === "bigint" || (typeof v === "number" && Number.isInteger(v))) {
      const b = Buffer.alloc(9);
      b[0] = 0xd3; // int64: every integer the same way (simple, and always right)
      b.writeBigInt64BE(BigInt(v), 1);
      parts.push(b);
    } else if (typeof v === "number") {
      const b = Buffer.alloc(9);
      b[0] = 0xcb;
      b.writeDoubleBE(v, 1);
      parts.push(b);
    } else if (typeof v === "string") {
      const s = Buffer.from(v, "utf8");
      const h = Buffer.alloc(5);
      h[0] = 0xdb;
      h.writeUInt32BE(s.length, 1);
      parts.push(h, s);
    } else if (Buffer.isBuffer(v)) {
      const h = Buffer.alloc(5);
      h[0] = 0xc6;
      h.writeUInt32BE(v.length, 1);
      parts.push(h, v);
    } else if (Array.isArray(v)) {
      const h = Buffer.alloc(5);
      h[0] = 0xdd;
      h.writeUInt32BE(v.length, 1);
      parts.push(h);
      v.forEach(write);
    } else if (typeof v === "object") {
      const keys = Object.keys(v);
      const h = Buffer.alloc(5);
      h[0] = 0xdf;
      h.writeUInt32BE(keys.length, 1);
      parts.push(h);
      for (const k of keys) {
        write(k);
        write(v[k]);
      }
    } else throw new Error(`cannot encode ${typeof v}`);
  };
  write(value);
  return Buffer.concat(parts);
}

function decode(buf) {
  let at = 0;
  const int = (v) => (v >= BigInt(Number.MIN_SAFE_INTEGER) && v <= BigInt(Number.MAX_SAFE_INTEGER) ? Number(v) : v);
  const take = (n) => {
    const out = buf.subarray(at, at + n);
    at += n;
    return out;
  };
  const str = (n) => take(n).toString("utf8");
  const arr = (n) => Array.from({ length: n }, () => read());
  const map = (n) => {
    const o = {};
    for (let i = 0; i < n; i++) {
      const k = read();
      o[k] = read();
    }
    return o;
  };
  const read = () => {
    const t = buf[at++];
    if (t <= 0x7f) return t;
    if (t >= 0xe0) return t - 0x100;
    if ((t & 0xf0) === 0x80) return map(t & 0x0f);
    if ((t & 0xf0) === 0x90) return arr(t & 0x0f);
    if ((t & 0xe0) === 0xa0) return str(t & 0x1f);
    switch (t) {
      case 0xc0: return null;
      case 0xc2: return false;
      case 0xc3: return true;
      case 0xc4: return take(take(1).readUInt8(0));
      case 0xc5: return take(take(2).readUInt16BE(0));
      case 0xc6: return take(take(4).readUInt32BE(0));
      case 0xca: return take(4).readFloatBE(0);
      case 0xcb: return take(8).readDoubleBE(0);
      case 0xcc: return take(1).readUInt8(0);
      case 0xcd: return take(2).readUInt16BE(0);
      case 0xce: return take(4).readUInt32BE(0);
      case 0xcf: return int(take(8).readBigUInt64BE(0));
      case 0xd0: return take(1).readInt8(0);
      case 0xd1: return take(2).readInt16BE(0);
      case 0xd2: return take(4).readInt32BE(0);
      case 0xd3: return int(take(8).readBigInt64BE(0));
      case 0xd9: return str(take(1).readUInt8(0));
      case 0xda: return str(take(2).readUInt16BE(0));
      case 0xdb: return str(take(4).readUInt32BE(0));
      case 0xdc: return arr(take(2).readUInt16BE(0));
      case 0xdd: return arr(take(4).readUInt32BE(0));
      case 0xde: return map(take(2).readUInt16BE(0));
      case 0xdf: return map(take(4).readUInt32BE(0));
      default: throw new Error(`msgpack type 0x${t.toString(16)} is not used by the protocol`);
    }
  };
  return read();
}

// ---- a connection: 4-byte big-endian length, then one msgpack map; replies matched by id ---------------
class Connection {
  static open(address, name) {
    const [host, port] = address.split(":");
    return new Promise((resolve, reject) => {
      const options = { host, port: Number(port) };
      const greet = async () => {
        socket.setNoDelay(true); // PROTOCOL.md: TCP_NODELAY, and each message in one write
        const conn = new Connection(socket);
        try {
          conn.hello = await conn.request("hello", { protocol: 1, client: name, ...(TOKEN ? { access_token: TOKEN } : {}) });
          resolve(conn);
        } catch (err) {
          reject(err);
        }
      };
      // TLS checks the server's certificate against the CA (its name or IP address included)
      const socket = TLS
        ? tls.connect({ ...options, servername: net.isIP(host) ? undefined : host, ca: CA ? fs.readFileSync(CA) : undefined }, greet)
        : net.connect(options, greet);
      socket.once("error", reject);
    });
  }

  constructor(socket) {
    this.socket = socket;
    this.nextId = 1;
    this.waiting = new Map();
    this.pending = Buffer.alloc(0);
    socket.on("data", (chunk) => this.received(chunk));
    socket.on("close", () => {
      for (const { reject } of this.waiting.values()) reject(new Error("the server closed the connection"));
      this.waiting.clear();
    });
  }

  received(chunk) {
    this.pending = Buffer.concat([this.pending, chunk]);
    while (this.pending.length >= 4) {
      const n = this.pending.readUInt32BE(0);
      if (this.pending.length < 4 + n) break;
      const reply = decode(this.pending.subarray(4, 4 + n));
      this.pending = this.pending.subarray(4 + n);
      const entry = this.waiting.get(reply.id);
      if (!entry) continue; // an error about an unreadable message has id null
      this.waiting.delete(reply.id);
      if (reply.ok) entry.resolve(reply);
      else entry.reject(new Error(`${reply.error.code}: ${reply.error.message}`));
    }
  }

  request(op, fields = {}) {
    const id = this.nextId++;
    const body = encode({ id, op, ...fields });
    const header = Buffer.alloc(4);
    header.writeUInt32BE(body.length, 0);
    return new Promise((resolve, reject) => {
      this.waiting.set(id, { resolve, reject });
      this.socket.write(Buffer.concat([header, body]));
    });
  }

  close() {
    this.socket.end();
  }
}

// ---- one round, the network driving ------------------------------------------------------------------
async function playRound(sim, predictor, task, seed, ask) {
  let reply = await sim.request("reset", { task, seed });
  // a recurrent model's state (PROTOCOL.md, "A recurrent model's state"): none at a round's start, then the
  // row each answer leaves goes out with the next frame, with the version of the model that made it
  let memory = {};
  const sums = {}; // the uncertainty scores asked for (PROTOCOL.md, "Uncertainty scores"), summed over frames
  for (let n = 1; ; n++) {
    const answer = await predictor.request("predict", { image: reply.frame, ...memory, ...ask });
    if (answer.state) memory = { state: answer.state, state_version: answer.model.version };
    for (const [name, value] of Object.entries(answer.scores || {})) sums[name] = (sums[name] || 0) + value;
    reply = await sim.request("step", { action: answer.action });
    if (reply.terminated || reply.truncated) {
      const means = Object.fromEntries(Object.entries(sums).map(([name, sum]) => [name, sum / n]));
      return { ...reply.info, scores: means };
    }
  }
}

async function main() {
  const args = process.argv.slice(2);
  const option = (name, fallback) => {
    const i = args.indexOf(name);
    return i >= 0 ? args[i + 1] : fallback;
  };
  const [simAddress, predictorAddress] = args.filter((a, i) => !a.startsWith("--") && !args[i - 1]?.startsWith("--"));
  if (!simAddress || !predictorAddress) {
    console.error(
      "usage: node node_client.js SIM_HOST:PORT PREDICTOR_HOST:PORT [--task T] [--seed S] [--rounds N] " +
        "[--scores disagreement,bald]",
    );
    process.exit(1);
  }
  const task = option("--task", "reach_flag");
  const first = Number(option("--seed", "1000000"));
  const rounds = Number(option("--rounds", "3"));
  const scores = option("--scores", "");
  const ask = scores ? { scores: scores.split(",") } : {};
  const sim = await Connection.open(simAddress, "node-example");
  const predictor = await Connection.open(predictorAddress, "node-example");
  if (sim.hello.server !== "simulator" || predictor.hello.server !== "predictor") {
    throw new Error(`expected a simulator and a predictor, found ${sim.hello.server} and ${predictor.hello.server}`);
  }
  const results = [];
  const started = Date.now();
  let frames = 0;
  for (let r = 0; r < rounds; r++) {
    const info = await playRound(sim, predictor, task, first + r, ask);
    frames += info.frames;
    const round = { seed: first + r, success: info.success, frames: info.frames, collisions: info.collisions };
    results.push(scores ? { ...round, mean_scores: info.scores } : round);
    console.log(`seed ${first + r}: ${info.success ? "success" : "failure"} after ${info.frames} frames`);
  }
  sim.close();
  predictor.close();
  const seconds = (Date.now() - started) / 1000;
  console.log(JSON.stringify({ task, rounds: results, frames_per_s: frames / seconds }));
}

main().catch((err) => {
  console.error(`node_client: ${err.message}`);
  process.exit(1);
});
