#include "server_process.h"

#include <arpa/inet.h>
#include <fcntl.h>
#include <grpcpp/generic/generic_stub.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <thread>

namespace stwam::server::testing {

TempDir::TempDir() {
  std::string tmpl = (std::filesystem::temp_directory_path() / "stwam-server-test-XXXXXX").string();
  char* made = mkdtemp(tmpl.data());
  path_ = made ? made : "/tmp";
}

TempDir::~TempDir() {
  std::error_code ec;
  if (path_ != "/tmp") std::filesystem::remove_all(path_, ec);
}

std::string ServerBinary() {
#ifdef STWAM_SERVER_BINARY
  return STWAM_SERVER_BINARY;
#else
  return "";
#endif
}

std::string LoadgenBinary() {
#ifdef STWAM_LOADGEN_BINARY
  return STWAM_LOADGEN_BINARY;
#else
  return "";
#endif
}

ServerProcess::~ServerProcess() {
  if (pid_ > 0) {
    kill(pid_, SIGKILL);
    waitpid(pid_, nullptr, 0);
  }
}

pid_t SpawnWithLog(const std::vector<std::string>& args, const std::string& log) {
  std::vector<char*> argv;
  for (const auto& a : args) argv.push_back(const_cast<char*>(a.c_str()));
  argv.push_back(nullptr);
  const pid_t pid = fork();
  if (pid == 0) {
    const int fd = open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    if (fd >= 0) {
      dup2(fd, 1);
      dup2(fd, 2);
    }
    execv(argv[0], argv.data());
    _exit(127);
  }
  return pid;
}

bool ServerProcess::Start(const std::vector<std::string>& extra_args, std::string* error) {
  const std::string bin = ServerBinary();
  const std::string port_file = dir_.File("ports.json");
  std::vector<std::string> args = {bin,
                                   "--preset=tiny",
                                   "--listen=127.0.0.1:0",
                                   "--metrics_listen=127.0.0.1:0",
                                   "--port_file=" + port_file,
                                   "--num_threads=1"};
  args.insert(args.end(), extra_args.begin(), extra_args.end());
  const std::string log_path = dir_.File("server.log");
  pid_ = SpawnWithLog(args, log_path);
  if (pid_ < 0) {
    *error = "fork failed";
    return false;
  }
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(180);
  while (std::chrono::steady_clock::now() < deadline) {
    std::ifstream in(port_file);
    if (in) {
      nlohmann::json j = nlohmann::json::parse(in, nullptr, /*allow_exceptions=*/false);
      if (j.is_object()) {
        grpc_port_ = j.value("grpc_port", 0);
        metrics_port_ = j.value("metrics_port", 0);
        return grpc_port_ > 0;
      }
    }
    int status = 0;
    if (waitpid(pid_, &status, WNOHANG) == pid_) {
      pid_ = -1;
      *error = "server exited early: " + log();
      return false;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  *error = "no port file after 180 s: " + log();
  return false;
}

std::shared_ptr<grpc::Channel> ServerProcess::Channel(std::shared_ptr<grpc::ChannelCredentials> creds) const {
  grpc::ChannelArguments args;
  args.SetMaxSendMessageSize(64 << 20);  // Let oversized requests reach the server's own limit.
  args.SetMaxReceiveMessageSize(64 << 20);
  return grpc::CreateCustomChannel(address(), creds, args);
}

bool ServerProcess::WaitServing(std::chrono::seconds timeout, std::shared_ptr<grpc::ChannelCredentials> creds) {
  auto stub = grpc::health::v1::Health::NewStub(Channel(creds));
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < deadline) {
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(2));
    grpc::health::v1::HealthCheckRequest req;
    grpc::health::v1::HealthCheckResponse resp;
    if (stub->Check(&ctx, req, &resp).ok() && resp.status() == grpc::health::v1::HealthCheckResponse::SERVING) {
      return true;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  return false;
}

int ServerProcess::Signal(int sig, std::chrono::seconds timeout) {
  if (pid_ <= 0) return -1;
  kill(pid_, sig);
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < deadline) {
    int status = 0;
    if (waitpid(pid_, &status, WNOHANG) == pid_) {
      pid_ = -1;
      return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  return -1;
}

std::string ServerProcess::log() const {
  std::ifstream in(dir_.File("server.log"));
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

std::string HttpGet(int port, const std::string& path) {
  int fd = socket(AF_INET, SOCK_STREAM, 0);
  if (fd < 0) return "";
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  if (connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) {
    close(fd);
    return "";
  }
  const std::string req = "GET " + path + " HTTP/1.0\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n";
  if (write(fd, req.data(), req.size()) != static_cast<ssize_t>(req.size())) {
    close(fd);
    return "";
  }
  std::string resp;
  char buf[4096];
  for (ssize_t n; (n = read(fd, buf, sizeof(buf))) > 0;) resp.append(buf, static_cast<size_t>(n));
  close(fd);
  const auto body = resp.find("\r\n\r\n");
  if (resp.compare(0, 12, "HTTP/1.1 200") != 0 && resp.compare(0, 12, "HTTP/1.0 200") != 0) return "";
  return body == std::string::npos ? "" : resp.substr(body + 4);
}

std::map<std::string, double> ParsePrometheus(const std::string& text) {
  std::map<std::string, double> out;
  std::istringstream in(text);
  std::string line;
  while (std::getline(in, line)) {
    if (line.empty() || line[0] == '#') continue;
    const auto sp = line.rfind(' ');
    if (sp == std::string::npos) continue;
    out[line.substr(0, sp)] = std::strtod(line.c_str() + sp + 1, nullptr);
  }
  return out;
}

namespace {

// Minimal protobuf wire reading for the reflection response: collects every length-delimited
// string that looks like a service name under list_services_response (field 6).
void CollectNames(const std::string& msg, int depth, std::vector<std::string>* names) {
  size_t i = 0;
  auto varint = [&](uint64_t* v) {
    *v = 0;
    for (int shift = 0; i < msg.size() && shift < 64; shift += 7) {
      const auto b = static_cast<unsigned char>(msg[i++]);
      *v |= uint64_t(b & 0x7f) << shift;
      if (!(b & 0x80)) return true;
    }
    return false;
  };
  while (i < msg.size()) {
    uint64_t key = 0, len = 0;
    if (!varint(&key)) return;
    const int field = static_cast<int>(key >> 3), type = static_cast<int>(key & 7);
    if (type == 0) {
      uint64_t ignored;
      if (!varint(&ignored)) return;
    } else if (type == 2) {
      if (!varint(&len) || i + len > msg.size()) return;
      const std::string sub = msg.substr(i, len);
      i += len;
      // ServerReflectionResponse.list_services_response = 6 -> ListServiceResponse.service = 1
      // -> ServiceResponse.name = 1.
      if (depth == 0 && field == 6) CollectNames(sub, 1, names);
      if (depth == 1 && field == 1) CollectNames(sub, 2, names);
      if (depth == 2 && field == 1) names->push_back(sub);
    } else if (type == 1) {
      i += 8;
    } else if (type == 5) {
      i += 4;
    } else {
      return;
    }
  }
}

}  // namespace

std::vector<std::string> ReflectionServices(const std::shared_ptr<grpc::Channel>& channel) {
  grpc::GenericStub stub(channel);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(10));
  grpc::CompletionQueue cq;
  auto call = stub.PrepareCall(&ctx, "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo", &cq);
  void* tag;
  bool ok;
  auto step = [&](intptr_t want) { return cq.Next(&tag, &ok) && ok && reinterpret_cast<intptr_t>(tag) == want; };
  std::vector<std::string> names;
  const std::string request("\x3a\x00", 2);  // ServerReflectionRequest{list_services: ""}.
  grpc::Slice slice(request);
  grpc::ByteBuffer out(&slice, 1);
  grpc::ByteBuffer in;
  call->StartCall(reinterpret_cast<void*>(1));
  bool good = step(1);
  if (good) {
    call->Write(out, reinterpret_cast<void*>(2));
    good = step(2);
  }
  if (good) {
    call->Read(&in, reinterpret_cast<void*>(3));
    good = step(3);
  }
  if (good) {
    std::vector<grpc::Slice> slices;
    (void)in.Dump(&slices);
    std::string bytes;
    for (const auto& s : slices) bytes.append(reinterpret_cast<const char*>(s.begin()), s.size());
    CollectNames(bytes, 0, &names);
    call->WritesDone(reinterpret_cast<void*>(4));
    step(4);
  } else {
    ctx.TryCancel();
  }
  grpc::Status st;
  call->Finish(&st, reinterpret_cast<void*>(5));
  cq.Shutdown();
  while (cq.Next(&tag, &ok)) {
  }
  return names;
}

}  // namespace stwam::server::testing
