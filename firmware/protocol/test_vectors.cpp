// Host test of the C++ protocol code against firmware/protocol/vectors.json.
//
//   test_vectors [path/to/vectors.json]
//
// Every valid vector must parse (in its direction) to its type and field values, and the
// Writer must write the same line back from the parsed values (vectors without extra
// fields); every invalid vector must be refused with its reason. Also checks the CRC's
// check value and the document's worked example. Exit code 0 only if everything passes.
//
// The JSON reader below is a small general one (objects, arrays, strings with \u escapes,
// integers, null, booleans): enough for vectors.json, which make_vectors.py writes with
// ensure_ascii (bytes >= 0x80 appear as \u00XX and are read back as one latin-1 byte).
#include "s2r_protocol.h"

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <map>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

namespace {

struct Json {
    enum Kind { NUL, BOOL, NUM, STR, ARR, OBJ } kind = NUL;
    long long num = 0;
    bool b = false;
    std::string str;
    std::vector<Json> arr;
    std::vector<std::pair<std::string, Json>> obj;
    const Json *get(const std::string &k) const {
        for (const auto &kv : obj)
            if (kv.first == k) return &kv.second;
        return nullptr;
    }
};

class Reader {
public:
    explicit Reader(const std::string &s) : s_(s) {}
    Json value() {
        ws();
        Json j;
        if (i_ >= s_.size()) fail("unexpected end");
        char c = s_[i_];
        if (c == '{') {
            j.kind = Json::OBJ;
            i_++;
            ws();
            if (peek() == '}') { i_++; return j; }
            for (;;) {
                ws();
                std::string k = string();
                ws();
                expect(':');
                j.obj.emplace_back(k, value());
                ws();
                if (peek() == ',') { i_++; continue; }
                expect('}');
                return j;
            }
        }
        if (c == '[') {
            j.kind = Json::ARR;
            i_++;
            ws();
            if (peek() == ']') { i_++; return j; }
            for (;;) {
                j.arr.push_back(value());
                ws();
                if (peek() == ',') { i_++; continue; }
                expect(']');
                return j;
            }
        }
        if (c == '"') {
            j.kind = Json::STR;
            j.str = string();
            return j;
        }
        if (s_.compare(i_, 4, "null") == 0) { i_ += 4; return j; }
        if (s_.compare(i_, 4, "true") == 0) { i_ += 4; j.kind = Json::BOOL; j.b = true; return j; }
        if (s_.compare(i_, 5, "false") == 0) { i_ += 5; j.kind = Json::BOOL; return j; }
        if (c == '-' || (c >= '0' && c <= '9')) {
            size_t st = i_;
            if (c == '-') i_++;
            while (i_ < s_.size() && s_[i_] >= '0' && s_[i_] <= '9') i_++;
            if (i_ < s_.size() && (s_[i_] == '.' || s_[i_] == 'e' || s_[i_] == 'E')) fail("non-integer number");
            j.kind = Json::NUM;
            j.num = std::strtoll(s_.substr(st, i_ - st).c_str(), nullptr, 10);
            return j;
        }
        fail("unexpected character");
        return j;
    }
    void end() {
        ws();
        if (i_ != s_.size()) fail("trailing text");
    }

private:
    [[noreturn]] void fail(const char *why) {
        std::fprintf(stderr, "vectors.json: %s at byte %zu\n", why, i_);
        std::exit(2);
    }
    char peek() { return i_ < s_.size() ? s_[i_] : 0; }
    void ws() {
        while (i_ < s_.size() && (s_[i_] == ' ' || s_[i_] == '\n' || s_[i_] == '\r' || s_[i_] == '\t')) i_++;
    }
    void expect(char c) {
        if (peek() != c) fail("unexpected character");
        i_++;
    }
    std::string string() {
        expect('"');
        std::string out;
        while (i_ < s_.size() && s_[i_] != '"') {
            char c = s_[i_++];
            if (c != '\\') { out += c; continue; }
            if (i_ >= s_.size()) fail("bad escape");
            char e = s_[i_++];
            switch (e) {
            case '"': out += '"'; break;
            case '\\': out += '\\'; break;
            case '/': out += '/'; break;
            case 'b': out += '\b'; break;
            case 'f': out += '\f'; break;
            case 'n': out += '\n'; break;
            case 'r': out += '\r'; break;
            case 't': out += '\t'; break;
            case 'u': {
                if (i_ + 4 > s_.size()) fail("bad \\u escape");
                unsigned v = (unsigned)std::strtoul(s_.substr(i_, 4).c_str(), nullptr, 16);
                i_ += 4;
                if (v > 0xFF) fail("\\u escape above U+00FF (the lines are latin-1 bytes)");
                out += (char)v;
                break;
            }
            default: fail("bad escape");
            }
        }
        expect('"');
        return out;
    }
    const std::string &s_;
    size_t i_ = 0;
};

int failures = 0;
int checks = 0;

void check(bool ok, const std::string &what) {
    checks++;
    if (!ok) {
        failures++;
        std::printf("FAIL %s\n", what.c_str());
    }
}

std::string show(const std::string &line) {
    std::string o;
    for (unsigned char c : line) {
        if (c >= 0x20 && c < 0x7F) o += (char)c;
        else {
            char b[8];
            std::snprintf(b, sizeof b, "\\x%02x", c);
            o += b;
        }
    }
    return o;
}

// The Writer writes the line back from the parsed message (decides signed/unsigned/hex from
// the expected JSON value, the number from the parsed Value).
std::string rewrite(const s2r::Message &m, const std::string &line, const Json &fields) {
    char buf[128];
    s2r::Writer w(buf, sizeof buf);
    w.begin(s2r::type_name(m.type));
    for (uint8_t k = 0; k < m.nfields; k++) {
        const s2r::Value &v = m.f[k];
        const Json *want = fields.get(s2r::field_name(m.type, k));
        if (!v.present) w.empty();
        else if (s2r::field_is_text(m.type, k)) w.str(std::string(line, v.off, v.len).c_str());
        else if (m.type == s2r::D_F && k == s2r::F_FLAGS) w.hex((uint16_t)v.num);
        else if (want && want->num < 0) w.i32(v.i());
        else w.u32(v.num);
    }
    uint8_t n = w.finish();
    return std::string(buf, n ? n - 1 : 0);  // without the '\n'
}

}  // namespace

int main(int argc, char **argv) {
    const char *path = argc > 1 ? argv[1] : "vectors.json";
    std::ifstream f(path, std::ios::binary);
    if (!f) {
        std::fprintf(stderr, "cannot read %s\n", path);
        return 2;
    }
    std::stringstream ss;
    ss << f.rdbuf();
    std::string text = ss.str();
    Reader rd(text);
    Json doc = rd.value();
    rd.end();

    // the CRC: its check value and the document's worked example
    check(s2r::crc8("123456789", 9) == 0xF4, "crc8(\"123456789\") == 0xF4");
    check(s2r::crc8("PING,7", 6) == 0x43, "crc8(\"PING,7\") == 0x43");

    const Json *valid = doc.get("valid");
    const Json *invalid = doc.get("invalid");
    if (!valid || !invalid || valid->kind != Json::ARR || invalid->kind != Json::ARR) {
        std::fprintf(stderr, "%s: no valid/invalid arrays\n", path);
        return 2;
    }
    int nvalid = 0, ninvalid = 0, nrewritten = 0;
    for (const Json &v : valid->arr) {
        const std::string &line = v.get("line")->str;
        std::string dir = v.get("direction")->str;
        const std::string &type = v.get("type")->str;
        const Json &fields = *v.get("fields");
        std::string where = "valid " + dir + " " + show(line);
        int before = failures;
        s2r::Message m;
        s2r::Reason r = s2r::parse_line(line.data(), line.size(), dir == "host" ? s2r::FROM_HOST : s2r::FROM_DEVICE, &m);
        check(r == s2r::OK, where + ": parsed as " + s2r::reason_name(r));
        if (r == s2r::OK) {
            check(type == s2r::type_name(m.type), where + ": type " + s2r::type_name(m.type) + ", expected " + type);
            check(fields.obj.size() == m.nfields, where + ": " + std::to_string(m.nfields) + " fields, the vector has " +
                                                      std::to_string(fields.obj.size()));
            for (const auto &kv : fields.obj) {
                int k = -1;
                for (uint8_t i = 0; i < m.nfields; i++)
                    if (kv.first == s2r::field_name(m.type, i)) k = i;
                check(k >= 0, where + ": no field " + kv.first);
                if (k < 0) continue;
                const s2r::Value &got = m.f[k];
                const Json &want = kv.second;
                std::string fw = where + ": field " + kv.first;
                if (want.kind == Json::NUL) {
                    check(!got.present, fw + " should be empty");
                } else if (want.kind == Json::STR) {
                    check(got.present && s2r::field_is_text(m.type, (uint8_t)k) &&
                              std::string(line, got.off, got.len) == want.str,
                          fw + " = " + std::string(line, got.off, got.len) + ", expected " + want.str);
                } else if (want.kind == Json::NUM) {
                    long long g = want.num < 0 ? (long long)got.i() : (long long)got.num;
                    check(got.present && !s2r::field_is_text(m.type, (uint8_t)k) && g == want.num,
                          fw + " = " + std::to_string(g) + ", expected " + std::to_string(want.num));
                } else {
                    check(false, fw + ": unexpected JSON kind");
                }
            }
            // the writer writes the same line (when the vector has no extra fields)
            std::string body = line;
            if (!body.empty() && body.back() == '\r') body.pop_back();
            size_t commas = 0;
            for (char c : body.substr(0, body.rfind('*')))
                if (c == ',') commas++;
            if (commas == m.nfields) {
                std::string again = rewrite(m, line, fields);
                check(again == body, where + ": Writer wrote " + show(again));
                nrewritten++;
            }
        }
        if (failures == before) nvalid++;
    }
    for (const Json &v : invalid->arr) {
        const std::string &line = v.get("line")->str;
        std::string dir = v.get("direction")->str;
        const std::string &reason = v.get("reason")->str;
        std::string where = "invalid " + dir + " " + show(line);
        s2r::Message m;
        s2r::Reason r = s2r::parse_line(line.data(), line.size(), dir == "host" ? s2r::FROM_HOST : s2r::FROM_DEVICE, &m);
        int before = failures;
        check(reason == s2r::reason_name(r), where + ": " + s2r::reason_name(r) + ", expected " + reason);
        if (failures == before) ninvalid++;
    }
    // the Writer refuses a line longer than 120 bytes
    {
        char buf[200];
        s2r::Writer w(buf, sizeof buf);
        w.begin("U");
        for (int i = 0; i < 20; i++) w.u32(4294967295UL);
        check(w.finish() == 0, "Writer refuses a line of more than 120 bytes");
    }
    std::printf("vectors: %d/%zu valid and %d/%zu invalid passed (%d written back); %d checks, %d failed\n", nvalid,
                valid->arr.size(), ninvalid, invalid->arr.size(), nrewritten, checks, failures);
    return failures == 0 && nvalid + ninvalid > 0 ? 0 : 1;
}
