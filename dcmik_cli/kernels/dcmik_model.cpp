// dcmik.h's model files, for the plain library (fastkin.py's plain_library compiles it beside fastkin.cpp):
// dcmik_model_open reads an exported .safetensors file's `solve.*` tensors (application/exported_solve.py
// writes them; docs/design.md §2.2a is the contract), checking every dtype, shape and byte range, and
// dcmik_model_solve runs dcmik_lm_solve_metres with them, as fast_exact.MetresSolve runs the torch
// extension's (the same source and flags: the same joints, tests/test_c_example.py).
//
// A safetensors file is an 8-byte little-endian header length n, n bytes of JSON {name: {"dtype", "shape",
// "data_offsets": [begin, end]}, "__metadata__": {key: string}}, then the tensors' bytes (offsets from
// there). The JSON is parsed here in full (a small recursive reader: objects, arrays, strings with their
// escapes, numbers, literals), so that a damaged header is refused, never half read; it is bounded (depth,
// values, no duplicate keys: exported_net.py's reader refuses those too), so a hostile header can neither
// exhaust the memory nor take the two readers to different tensors. The tensors must fill the data back to
// back, as the Python reader and the safetensors library require.
#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <exception>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "dcmik.h"

namespace {

constexpr uint64_t MAX_HEADER = 100000000;  // exported.py's MAX_HEADER
constexpr int MAX_DEPTH = 64;
constexpr int64_t MAX_VALUES = 1000000;  // JSON values in a header: a model's is a few hundred
// limits.py's MAX_DOF, MAX_BLOCKS, MAX_CELLS, MAX_STEP_WIDTH: a larger size is a corrupt file, not a model
constexpr int64_t MAX_DOF = 30000, MAX_BLOCKS = 10000, MAX_CELLS = 1000, MAX_STEP_WIDTH = 3;
constexpr int FORMAT = 1;  // exported_solve.FORMAT
constexpr const char* METADATA = "dcmik";  // exported_net.METADATA_KEY: the checkpoint's JSON

struct Json {
  enum Kind { Null, Bool, Number, String, Array, Object } kind = Null;
  bool flag = false, integral = false;
  double number = 0.0;
  int64_t integer = 0;
  std::string text;
  std::vector<Json> items;
  std::vector<std::pair<std::string, Json>> members;

  const Json* get(const std::string& key) const {
    for (const auto& m : members)
      if (m.first == key) return &m.second;
    return nullptr;
  }
};

struct Reader {
  const char *p, *end;
  bool ok = true;
  int64_t values = 0;
  const char* why = nullptr;  // a limit's reason, where one was hit

  void ws() {
    while (p < end && (*p == ' ' || *p == '\t' || *p == '\n' || *p == '\r')) ++p;
  }
  bool fail(const char* reason = nullptr) {
    if (reason && !why) why = reason;
    return ok = false;
  }
  bool literal(const char* word) {
    const size_t n = std::strlen(word);
    if (size_t(end - p) < n || std::memcmp(p, word, n) != 0) return fail();
    p += n;
    return true;
  }
  static void utf8(std::string& out, uint32_t c) {
    if (c < 0x80) {
      out += char(c);
    } else if (c < 0x800) {
      out += char(0xC0 | (c >> 6)), out += char(0x80 | (c & 0x3F));
    } else if (c < 0x10000) {
      out += char(0xE0 | (c >> 12)), out += char(0x80 | ((c >> 6) & 0x3F)), out += char(0x80 | (c & 0x3F));
    } else {
      out += char(0xF0 | (c >> 18)), out += char(0x80 | ((c >> 12) & 0x3F));
      out += char(0x80 | ((c >> 6) & 0x3F)), out += char(0x80 | (c & 0x3F));
    }
  }
  bool hex4(uint32_t& c) {
    if (end - p < 4) return fail();
    c = 0;
    for (int k = 0; k < 4; ++k, ++p) {
      const char h = *p;
      c = c * 16 + (h >= '0' && h <= '9' ? h - '0' : h >= 'a' && h <= 'f' ? h - 'a' + 10 : h >= 'A' && h <= 'F' ? h - 'A' + 10 : 99);
      if (c > 0xFFFF) return fail();
    }
    return true;
  }
  bool string(std::string& out) {
    if (p >= end || *p != '"') return fail();
    ++p;
    while (p < end && *p != '"') {
      const unsigned char ch = static_cast<unsigned char>(*p);
      if (ch < 0x20) return fail();
      if (ch != '\\') {
        out += *p++;
        continue;
      }
      if (++p >= end) return fail();
      const char e = *p++;
      if (e == '"' || e == '\\' || e == '/') out += e;
      else if (e == 'b') out += '\b';
      else if (e == 'f') out += '\f';
      else if (e == 'n') out += '\n';
      else if (e == 'r') out += '\r';
      else if (e == 't') out += '\t';
      else if (e == 'u') {
        uint32_t c;
        if (!hex4(c)) return false;
        if (c >= 0xD800 && c < 0xDC00) {  // a surrogate pair
          uint32_t lo;
          if (end - p < 2 || p[0] != '\\' || p[1] != 'u') return fail();
          p += 2;
          if (!hex4(lo) || lo < 0xDC00 || lo >= 0xE000) return fail();
          c = 0x10000 + ((c - 0xD800) << 10) + (lo - 0xDC00);
        }
        utf8(out, c);
      } else {
        return fail();
      }
    }
    if (p >= end) return fail();
    ++p;
    return true;
  }
  bool number(Json& v) {
    const char* s = p;
    if (p < end && *p == '-') ++p;
    bool digits = false, frac = false;
    while (p < end && ((*p >= '0' && *p <= '9') || *p == '.' || *p == 'e' || *p == 'E' || *p == '+' || *p == '-')) {
      digits |= *p >= '0' && *p <= '9';
      frac |= *p == '.' || *p == 'e' || *p == 'E';
      ++p;
    }
    if (!digits) return fail();
    const std::string t(s, p);
    char* stop = nullptr;
    v.kind = Json::Number, v.number = std::strtod(t.c_str(), &stop);
    if (*stop) return fail();
    if (!frac) {
      errno = 0;
      v.integer = std::strtoll(t.c_str(), &stop, 10);
      v.integral = errno == 0 && !*stop;
    }
    return true;
  }
  // an object's keys are distinct (sorted copies compared: no quadratic scan of a large object)
  bool unique(const Json& v) {
    std::vector<const std::string*> keys;
    keys.reserve(v.members.size());
    for (const auto& m : v.members) keys.push_back(&m.first);
    std::sort(keys.begin(), keys.end(), [](const std::string* a, const std::string* b) { return *a < *b; });
    for (size_t k = 1; k < keys.size(); ++k)
      if (*keys[k] == *keys[k - 1]) return fail("a key twice in one object");
    return true;
  }
  bool value(Json& v, int depth) {
    ws();
    if (depth > MAX_DEPTH) return fail("nested deeper than 64");
    if (++values > MAX_VALUES) return fail("more than a million values");
    if (p >= end) return fail();
    if (*p == '{') {
      v.kind = Json::Object, ++p, ws();
      if (p < end && *p == '}') return ++p, true;
      for (;;) {
        std::string key;
        ws();
        if (!string(key)) return false;
        ws();
        if (p >= end || *p != ':') return fail();
        ++p;
        v.members.emplace_back(std::move(key), Json());
        if (!value(v.members.back().second, depth + 1)) return false;
        ws();
        if (p < end && *p == ',') {
          ++p;
          continue;
        }
        if (p < end && *p == '}') return ++p, unique(v);
        return fail();
      }
    }
    if (*p == '[') {
      v.kind = Json::Array, ++p, ws();
      if (p < end && *p == ']') return ++p, true;
      for (;;) {
        v.items.emplace_back();
        if (!value(v.items.back(), depth + 1)) return false;
        ws();
        if (p < end && *p == ',') {
          ++p;
          continue;
        }
        if (p < end && *p == ']') return ++p, true;
        return fail();
      }
    }
    if (*p == '"') return v.kind = Json::String, string(v.text);
    if (*p == 't') return v.kind = Json::Bool, v.flag = true, literal("true");
    if (*p == 'f') return v.kind = Json::Bool, literal("false");
    if (*p == 'n') return literal("null");
    return number(v);
  }
};

bool parse(const std::string& text, Json& out, const char** why = nullptr) {
  Reader r{text.data(), text.data() + text.size()};
  const bool ok = r.value(out, 0) && (r.ws(), r.p == r.end);
  if (!ok && why) *why = r.why;
  return ok;
}

}  // namespace

struct dcmik_model {
  int64_t dof = 0;
  std::vector<double> chain, lower, upper, checks, start, weights, gains, fparams;
  std::vector<int64_t> dims, iparams;
  std::unique_ptr<bool[]> free, turns;
  std::vector<double> net_storage[13];  // the model's arrays (float32 or float64), 8-byte aligned
  const void* net[13] = {};
};

namespace {

struct File {
  std::FILE* f = nullptr;
  uint64_t size = 0, base = 0;  // the file's bytes; where the tensors' bytes begin
  Json header;
  ~File() {
    if (f) std::fclose(f);
  }
};

struct Failure {
  std::string why;
};

// a header's key as a message shows it: printable ASCII (anything else '?'), at most 60 characters, so the
// message stays one line whatever the file holds
std::string shown(const std::string& key, size_t most = 60) {
  std::string out;
  for (size_t k = 0; k < key.size() && k < most; ++k) out += key[k] >= 0x20 && key[k] < 0x7F ? key[k] : '?';
  return key.size() > most ? out + "..." : out;
}

// Where tensor `name` of dtype `dtype` and shape `shape` (items of `itemsize` bytes) lies in the file: its
// first byte, checked (the dtype, the shape, the byte range within the file) before anything is allocated
uint64_t locate(const File& file, const std::string& name, const char* dtype, const std::vector<int64_t>& shape,
                size_t itemsize, uint64_t& bytes) {
  const Json* t = file.header.get(name);
  if (!t) throw Failure{"it has no tensor " + name};
  const Json *dt = t->get("dtype"), *sh = t->get("shape"), *off = t->get("data_offsets");
  if (!dt || dt->kind != Json::String || dt->text != dtype)
    throw Failure{name + " is not " + dtype + (dt && dt->kind == Json::String ? " but " + shown(dt->text) : "")};
  std::string want = "[", got = "[";
  for (size_t k = 0; k < shape.size(); ++k) want += (k ? ", " : "") + std::to_string(shape[k]);
  bool same = sh && sh->kind == Json::Array && sh->items.size() == shape.size();
  if (sh && sh->kind == Json::Array)
    for (size_t k = 0; k < sh->items.size(); ++k) {
      const Json& d = sh->items[k];
      got += (k ? ", " : "") + (d.integral ? std::to_string(d.integer) : std::string("?"));
      same = same && d.integral && k < shape.size() && d.integer == shape[k];
    }
  if (!same) throw Failure{name + " has shape " + got + "], not " + want + "]"};
  const uint64_t room = file.size - file.base;
  bytes = itemsize;
  for (int64_t d : shape) {  // at most the file's bytes, or no such range: no overflow
    if (d < 0 || (d > 0 && bytes > room / uint64_t(d))) throw Failure{name + " is larger than the file"};
    bytes *= uint64_t(d);
  }
  if (!off || off->kind != Json::Array || off->items.size() != 2 || !off->items[0].integral ||
      !off->items[1].integral || off->items[0].integer < 0 || off->items[1].integer < off->items[0].integer ||
      uint64_t(off->items[1].integer - off->items[0].integer) != bytes || uint64_t(off->items[1].integer) > room)
    throw Failure{name + "'s data_offsets do not hold its " + std::to_string(bytes) + " bytes within the file"};
  return file.base + uint64_t(off->items[0].integer);
}

// tensor `name` read into a vector of T (8-byte aligned storage for the model's float32 arrays too)
template <typename T>
std::vector<T> read_tensor(const File& file, const std::string& name, const char* dtype,
                           const std::vector<int64_t>& shape, size_t itemsize) {
  uint64_t bytes = 0;
  const uint64_t at = locate(file, name, dtype, shape, itemsize, bytes);
  std::vector<T> out(size_t((bytes + sizeof(T) - 1) / sizeof(T)));
  if (std::fseek(file.f, long(at), SEEK_SET) != 0 || std::fread(out.data(), 1, bytes, file.f) != bytes)
    throw Failure{"the bytes of " + name + " could not be read"};
  return out;
}

std::vector<double> f64(const File& file, const char* name, std::vector<int64_t> shape) {
  std::vector<double> v = read_tensor<double>(file, std::string("solve.") + name, "F64", shape, 8);
  for (double x : v)
    if (!std::isfinite(x)) throw Failure{std::string("solve.") + name + " holds a number that is not finite"};
  return v;
}

std::vector<int64_t> i64(const File& file, const char* name, int64_t n) {
  return read_tensor<int64_t>(file, std::string("solve.") + name, "I64", {n}, 8);
}

std::unique_ptr<bool[]> flags(const File& file, const char* name, int64_t n) {
  const std::vector<unsigned char> raw = read_tensor<unsigned char>(file, std::string("solve.") + name, "U8", {n}, 1);
  std::unique_ptr<bool[]> out(new bool[n]);
  for (int64_t k = 0; k < n; ++k) out[k] = raw[k] != 0;
  return out;
}

// Why a file has no `solve.*` group: its header's dcmik.c_solve reason, where it says one
std::string no_group(const File& file) {
  const Json* meta = file.header.get("__metadata__");
  const Json* c = meta ? meta->get("dcmik.c_solve") : nullptr;
  Json inner;
  if (c && c->kind == Json::String && parse(c->text, inner)) {
    const Json* reason = inner.get("reason");
    if (reason && reason->kind == Json::String) return "the C solve cannot run its model: " + shown(reason->text, 300);
  }
  if (!meta || !meta->get("dcmik")) return "it is not a dcmik model (no dcmik metadata)";
  return "it has no solve.* tensors (export it again with this dcmik: dcmik export --model M --out F.safetensors)";
}

// The group is the file's own model and arm: its 13 arrays the weights `dcmik solve` reads
// (state_dict.*, exported_net.NET_ORDER's names; float32 there, float32 or float64 here: the same values)
// and its chain as long as the arm's dof says (the dcmik metadata), so that a damaged or edited copy cannot
// make the C solve answer otherwise than dcmik does with the same file. A file without the weights (or the
// metadata) has nothing to compare with.
void same_as_the_weights(const dcmik_model& m, const File& file, const std::vector<int64_t> (&shapes)[13], bool f32) {
  static const char* const names[13] = {"layer1.weight", "layer1.bias", "layer1.peep", "layer1.v",
                                        "layer2.weight", "layer2.bias", "layer2.peep", "layer2.v",
                                        "out.weight",    "out.bias",    "in_mean",     "in_std", "out_std"};
  for (int i = 0; i < 13; ++i) {
    const std::string name = std::string("state_dict.") + names[i];
    const Json* entry = file.header.get(name);
    if (!m.net[i] || !entry) continue;
    const Json* dt = entry->get("dtype");
    const bool s32 = dt && dt->kind == Json::String && dt->text == "F32";
    const std::vector<double> w = read_tensor<double>(file, name, s32 ? "F32" : "F64", shapes[i], s32 ? 4 : 8);
    size_t count = 1;
    for (int64_t d : shapes[i]) count *= size_t(d);
    const auto at = [](const std::vector<double>& v, bool narrow, size_t k) {
      return narrow ? double(reinterpret_cast<const float*>(v.data())[k]) : v[k];
    };
    for (size_t k = 0; k < count; ++k)
      if (!(at(w, s32, k) == at(m.net_storage[i], f32, k)))
        throw Failure{"solve.net." + std::to_string(i) + " is not its weights " + name + " (a damaged or edited file)"};
  }
  const Json* meta = file.header.get("__metadata__");
  const Json* text = meta ? meta->get(METADATA) : nullptr;
  Json d;
  if (!text || text->kind != Json::String || !parse(text->text, d)) return;
  const Json* arm = d.get("arm");
  const Json* dof = arm ? arm->get("dof") : nullptr;
  if (dof && dof->integral && dof->integer != m.dof)
    throw Failure{"solve.chain has " + std::to_string(m.dof) + " joints, its arm " + std::to_string(dof->integer) +
                  " (a damaged or edited file)"};
}

void load(dcmik_model& m, File& file) {  // throws Failure
  unsigned char head[8];
  if (std::fread(head, 1, 8, file.f) != 8) throw Failure{"it is not a safetensors file (shorter than 8 bytes)"};
  uint64_t n = 0;
  for (int k = 7; k >= 0; --k) n = n * 256 + head[k];
  if (n == 0 || n > MAX_HEADER || n > file.size - 8) throw Failure{"it is not a safetensors file (its header length)"};
  std::string text(n, '\0');
  if (std::fread(text.data(), 1, n, file.f) != n) throw Failure{"its header could not be read"};
  const char* why = nullptr;
  if (!parse(text, file.header, &why) || file.header.kind != Json::Object)
    throw Failure{"it is not a safetensors file (its header is not a JSON object" +
                  (why ? std::string(": ") + why : "") + ")"};
  file.base = 8 + n;
  // every tensor's bytes within the file, back to back, and the file no longer than they are: a file cut
  // short or grown is refused as a whole, whichever tensor its damage is in
  std::vector<std::pair<uint64_t, uint64_t>> spans;
  for (const auto& [key, t] : file.header.members) {
    if (key == "__metadata__") continue;
    const Json* off = t.get("data_offsets");
    if (t.kind != Json::Object || t.members.size() != 3 || !t.get("dtype") || !t.get("shape") || !off ||
        off->kind != Json::Array || off->items.size() != 2 || !off->items[0].integral || !off->items[1].integral ||
        off->items[0].integer < 0 || off->items[1].integer < off->items[0].integer)
      throw Failure{"it is not a safetensors file (" + shown(key) + " is not dtype, shape and data_offsets)"};
    spans.emplace_back(uint64_t(off->items[0].integer), uint64_t(off->items[1].integer));
  }
  std::sort(spans.begin(), spans.end());
  uint64_t last = 0;
  for (const auto& [begin, end] : spans) {
    if (begin != last)
      throw Failure{std::string("its tensors ") + (begin < last ? "overlap" : "leave a hole") + " at byte " +
                    std::to_string(std::min(begin, last)) + " of its data (a damaged file)"};
    last = end;
  }
  if (last != file.size - file.base)
    throw Failure{"its tensors' bytes end at " + std::to_string(last) + ", its data at " +
                  std::to_string(file.size - file.base) + " (a damaged or cut file)"};
  if (!file.header.get("solve.chain")) throw Failure{no_group(file)};
  const Json* meta = file.header.get("__metadata__");
  const Json* c = meta ? meta->get("dcmik.c_solve") : nullptr;
  Json inner;
  const Json* format = c && c->kind == Json::String && parse(c->text, inner) ? inner.get("format") : nullptr;
  if (!format || !format->integral || format->integer != FORMAT)
    throw Failure{"its solve.* tensors are not of format " + std::to_string(FORMAT) + " (dcmik.c_solve metadata)"};
  const Json* chain = file.header.get("solve.chain")->get("shape");
  if (!chain || chain->kind != Json::Array || chain->items.size() != 2 || !chain->items[0].integral ||
      chain->items[0].integer < 2 || chain->items[0].integer > MAX_DOF + 1)
    throw Failure{"solve.chain is not (dof + 1, 16)"};
  const int64_t dof = m.dof = chain->items[0].integer - 1;
  m.chain = f64(file, "chain", {dof + 1, 16});
  m.lower = f64(file, "lower", {dof}), m.upper = f64(file, "upper", {dof}), m.start = f64(file, "start", {dof});
  m.checks = f64(file, "checks", {5}), m.weights = f64(file, "weights", {9}), m.gains = f64(file, "gains", {9});
  m.fparams = f64(file, "fparams", {6});
  m.free = flags(file, "free", dof), m.turns = flags(file, "full_turn", dof);
  m.dims = i64(file, "dims", 4), m.iparams = i64(file, "iparams", 11);
  const int64_t B = m.dims[0], C = m.dims[1], w = m.dims[2];  // bounded before any product of them
  if (B < 1 || C < 1 || w < 1 || B > MAX_BLOCKS || C > MAX_CELLS || w > MAX_STEP_WIDTH || dof % w ||
      (m.dims[3] != 0 && m.dims[3] != 1))
    throw Failure{"solve.dims [B, C, w, float32] do not describe a model of this arm"};
  const int64_t H = B * C, G = 3 * B + H;
  const std::vector<int64_t>& ip = m.iparams;  // [lazy, -, starts, iterations, patience, stall_after, seed, ...]
  const int64_t iterations = ip[3], pad_limit = ip[9];
  if (iterations < 1 || iterations + 1 > pad_limit || pad_limit > 10000000 || ip[2] < 1 || ip[2] > 100000 ||
      ip[4] < 0 || ip[5] < 0 || ip[6] < 0 || ip[10] < 1)
    throw Failure{"solve.iparams are not a solve's settings (iterations, starts, patience, stall, seed, pad limit, "
                  "jacobian_every)"};
  const std::vector<double>& f = m.fparams;  // [damping, pos_tol, rot_tol, stall gain, stall rel, position_only]
  if (!(f[0] > 0 && f[1] > 0 && f[2] > 0))
    throw Failure{"solve.fparams are not a solve's settings (damping and tolerances must be positive)"};
  for (int k = 0; k < 9; ++k)
    if (m.weights[k] < 0 || m.gains[k] < 0) throw Failure{"solve.weights and solve.gains must not be negative"};
  for (int64_t j = 0; j < dof; ++j)
    if (!(m.lower[j] <= m.upper[j])) throw Failure{"solve.lower is above solve.upper"};
  if (!(m.checks[0] > 0 && m.checks[1] > 0 && m.checks[2] > 0 && m.checks[3] >= 0 && m.checks[4] >= 0 &&
        m.checks[4] <= 1))
    throw Failure{"solve.checks [scale, max coordinate, reach, start slack, half-turn w] are out of range"};
  // [W1, b1, P1, V1, W2, b2, P2, V2, Wo, bo, in_mean, in_std, out_std]: fast_exact.model_tensors' shapes
  const std::vector<int64_t> shapes[13] = {{w + H, G}, {G}, {3, C, B}, {3, 3, B}, {H, G}, {G}, {3, C, B},
                                           {3, 3, B}, {9, H}, {9},  {w},       {w},       {9}};
  const bool f32 = m.dims[3] == 1, links = file.header.get("solve.net.3") != nullptr;
  if (links != (file.header.get("solve.net.7") != nullptr)) throw Failure{"solve.net.3 and solve.net.7 go together"};
  for (int i = 0; i < 13; ++i) {
    if ((i == 3 || i == 7) && !links) continue;  // the LSTM: no gate links
    const std::string name = "solve.net." + std::to_string(i);
    m.net_storage[i] = read_tensor<double>(file, name, f32 ? "F32" : "F64", shapes[i], f32 ? 4 : 8);
    m.net[i] = m.net_storage[i].data();
    // the weights finite, the standard deviations positive (exported_net.py's checks): a model that would
    // solve to NaN or give its start back is refused here, not at every solve
    size_t count = 1;
    for (int64_t d : shapes[i]) count *= size_t(d);
    for (size_t k = 0; k < count; ++k) {
      const double x = f32 ? double(reinterpret_cast<const float*>(m.net[i])[k]) : m.net_storage[i][k];
      if (!std::isfinite(x)) throw Failure{name + " holds a number that is not finite"};
      if (i >= 11 && !(x > 0)) throw Failure{name + " (a standard deviation) is not positive"};
    }
  }
  same_as_the_weights(m, file, shapes, f32);
}

void say(char* err, size_t errlen, const std::string& text) {
  if (!err || !errlen) return;
  const size_t n = std::min(errlen - 1, text.size());
  std::memcpy(err, text.data(), n);
  err[n] = '\0';
}

}  // namespace

extern "C" __attribute__((visibility("default"))) dcmik_model* dcmik_model_open(const char* path, char* err,
                                                                               size_t errlen) {
  if (!path) return say(err, errlen, "dcmik_model_open: no path"), nullptr;
  try {
    File file;
    // without blocking (a FIFO would wait for a writer forever), and a regular file only: a FIFO, a device
    // (/dev/zero has no end) or a directory has no size to check the header against
    const int fd = ::open(path, O_RDONLY | O_NONBLOCK | O_CLOEXEC);
    if (fd < 0) return say(err, errlen, std::string(path) + ": cannot open it (" + std::strerror(errno) + ")"), nullptr;
    struct stat st {};
    if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
      ::close(fd);
      return say(err, errlen, std::string(path) + ": it is not a regular file (a directory, FIFO or device)"), nullptr;
    }
    file.f = ::fdopen(fd, "rb");
    if (!file.f) {
      ::close(fd);
      return say(err, errlen, std::string(path) + ": cannot read it"), nullptr;
    }
    file.size = uint64_t(st.st_size);
    std::unique_ptr<dcmik_model> m(new dcmik_model());
    load(*m, file);
    say(err, errlen, "");
    return m.release();
  } catch (const Failure& f) {
    say(err, errlen, std::string(path) + ": " + f.why);
  } catch (const std::exception& e) {  // out of memory
    say(err, errlen, std::string(path) + ": " + e.what());
  }
  return nullptr;
}

extern "C" __attribute__((visibility("default"))) int64_t dcmik_model_dof(const dcmik_model* m) {
  return m ? m->dof : -1;
}

extern "C" __attribute__((visibility("default"))) int64_t dcmik_model_solve(const dcmik_model* m, const double pose[7],
                                                                            const double* start, double* q_out,
                                                                            double* achieved7, double* pos_err_m,
                                                                            double* rot_err_rad) {
  if (!m || !pose || !q_out) return 2;
  try {
    const int64_t dof = m->dof, tlen = m->iparams[3] + 1;
    std::vector<double> fb(size_t(dof + 27)), tb(size_t(2 * tlen));
    int64_t nb[5];
    DcmikSolveArgs a{};
    a.chain = m->chain.data(), a.dof = dof, a.targets = pose, a.N = 1, a.W = 7;
    a.b = start ? start : m->start.data(), a.R = 1;
    a.lo = m->lower.data(), a.hi = m->upper.data(), a.free = m->free.get(), a.weights = m->weights.data();
    a.gains = m->gains.data(), a.f = m->fparams.data(), a.n = m->iparams.data(), a.turns = m->turns.get();
    a.c = m->checks.data(), a.first = 0, a.threads = 1;
    a.fb = fb.data(), a.nb = nb, a.tb = tb.data(), a.tlen = tlen, a.net = m->net, a.dims = m->dims.data();
    const int64_t rc = dcmik_lm_solve_metres(&a);
    if (rc != 0) return rc;
    std::copy(fb.begin(), fb.begin() + dof, q_out);  // fb: [q | pose9 | pos_err | rot_err | xyzquat | targets9]
    if (achieved7) std::copy(fb.begin() + dof + 11, fb.begin() + dof + 18, achieved7);
    if (pos_err_m) *pos_err_m = fb[size_t(dof + 9)] * m->checks[0];  // arm lengths to metres, as IK.solve
    if (rot_err_rad) *rot_err_rad = fb[size_t(dof + 10)];
    return 0;
  } catch (const std::exception&) {  // out of memory
    return 2;
  }
}

extern "C" __attribute__((visibility("default"))) void dcmik_model_close(dcmik_model* m) { delete m; }
