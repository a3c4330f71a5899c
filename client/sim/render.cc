#include "client/sim/render.h"

#include <EGL/egl.h>
#include <EGL/eglext.h>
#include <GL/osmesa.h>
#include <dlfcn.h>

#include <chrono>
#include <cstring>
#include <stdexcept>

namespace stwam::sim {

GlBackend ParseGlBackend(const std::string& name) {
  if (name == "osmesa") return GlBackend::kOsmesa;
  if (name == "egl") return GlBackend::kEgl;
  throw std::invalid_argument("unknown GL backend '" + name + "' (known: osmesa, egl)");
}

// The GL context. EGL is loaded with dlopen so that OSMesa-only machines need no libEGL and the
// two GL stacks never share the process unless asked for.
struct Renderer::Gl {
  GlBackend backend;
  // OSMesa
  OSMesaContext osmesa = nullptr;
  std::vector<unsigned char> osmesa_buffer;
  int osmesa_width = 0, osmesa_height = 0;
  // EGL
  void* egl_lib = nullptr;
  EGLDisplay egl_display = EGL_NO_DISPLAY;
  EGLContext egl_context = EGL_NO_CONTEXT;
  decltype(&eglTerminate) egl_terminate = nullptr;
  decltype(&eglDestroyContext) egl_destroy_context = nullptr;
  decltype(&eglMakeCurrent) egl_make_current = nullptr;

  ~Gl() {
    if (osmesa) OSMesaDestroyContext(osmesa);
    if (egl_context != EGL_NO_CONTEXT) {
      egl_make_current(egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT);
      egl_destroy_context(egl_display, egl_context);
    }
    if (egl_display != EGL_NO_DISPLAY) egl_terminate(egl_display);
    // libEGL stays loaded: unloading GL drivers at exit is a known source of crashes.
  }

  // GL contexts are per thread and several renderers may exist: bind ours before drawing.
  void MakeCurrent() {
    if (osmesa) {
      OSMesaMakeCurrent(osmesa, osmesa_buffer.data(), GL_UNSIGNED_BYTE, osmesa_width, osmesa_height);
    } else if (egl_context != EGL_NO_CONTEXT) {
      egl_make_current(egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, egl_context);
    }
  }

  void InitOsmesa(int width, int height) {
    osmesa_width = width;
    osmesa_height = height;
    osmesa = OSMesaCreateContextExt(OSMESA_RGBA, 24, 8, 0, nullptr);
    if (!osmesa) throw std::runtime_error("OSMesaCreateContextExt failed");
    osmesa_buffer.resize(static_cast<size_t>(width) * height * 4);
    if (!OSMesaMakeCurrent(osmesa, osmesa_buffer.data(), GL_UNSIGNED_BYTE, width, height)) {
      throw std::runtime_error("OSMesaMakeCurrent failed");
    }
  }

  template <typename F>
  F Sym(const char* name) {
    void* p = dlsym(egl_lib, name);
    if (!p) throw std::runtime_error(std::string("libEGL lacks ") + name);
    return reinterpret_cast<F>(p);
  }

  void InitEgl() {
    egl_lib = dlopen("libEGL.so.1", RTLD_NOW | RTLD_GLOBAL);
    if (!egl_lib) throw std::runtime_error(std::string("cannot load libEGL.so.1: ") + dlerror());
    auto get_proc = Sym<decltype(&eglGetProcAddress)>("eglGetProcAddress");
    auto initialize = Sym<decltype(&eglInitialize)>("eglInitialize");
    auto choose_config = Sym<decltype(&eglChooseConfig)>("eglChooseConfig");
    auto bind_api = Sym<decltype(&eglBindAPI)>("eglBindAPI");
    auto create_context = Sym<decltype(&eglCreateContext)>("eglCreateContext");
    auto get_error = Sym<decltype(&eglGetError)>("eglGetError");
    egl_terminate = Sym<decltype(&eglTerminate)>("eglTerminate");
    egl_destroy_context = Sym<decltype(&eglDestroyContext)>("eglDestroyContext");
    egl_make_current = Sym<decltype(&eglMakeCurrent)>("eglMakeCurrent");
    auto get_platform_display = reinterpret_cast<PFNEGLGETPLATFORMDISPLAYEXTPROC>(get_proc("eglGetPlatformDisplayEXT"));
    if (!get_platform_display) throw std::runtime_error("EGL lacks eglGetPlatformDisplayEXT");
    egl_display = get_platform_display(EGL_PLATFORM_SURFACELESS_MESA, EGL_DEFAULT_DISPLAY, nullptr);
    EGLint major = 0, minor = 0;
    if (egl_display == EGL_NO_DISPLAY || !initialize(egl_display, &major, &minor)) {
      egl_display = EGL_NO_DISPLAY;
      throw std::runtime_error("eglInitialize (surfaceless platform) failed, error " + std::to_string(get_error()));
    }
    const EGLint attribs[] = {EGL_RED_SIZE,
                              8,
                              EGL_GREEN_SIZE,
                              8,
                              EGL_BLUE_SIZE,
                              8,
                              EGL_ALPHA_SIZE,
                              8,
                              EGL_DEPTH_SIZE,
                              24,
                              EGL_STENCIL_SIZE,
                              8,
                              EGL_RENDERABLE_TYPE,
                              EGL_OPENGL_BIT,
                              EGL_SURFACE_TYPE,
                              EGL_PBUFFER_BIT,
                              EGL_NONE};
    EGLConfig config;
    EGLint n = 0;
    if (!choose_config(egl_display, attribs, &config, 1, &n) || n < 1) {
      throw std::runtime_error("eglChooseConfig found no OpenGL config");
    }
    if (!bind_api(EGL_OPENGL_API)) throw std::runtime_error("eglBindAPI(EGL_OPENGL_API) failed");
    egl_context = create_context(egl_display, config, EGL_NO_CONTEXT, nullptr);
    if (egl_context == EGL_NO_CONTEXT) throw std::runtime_error("eglCreateContext failed");
    if (!egl_make_current(egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, egl_context)) {
      throw std::runtime_error("eglMakeCurrent (surfaceless) failed");
    }
  }
};

Renderer::Renderer(const mjModel* model, GlBackend backend) : gl_(std::make_unique<Gl>()) {
  gl_->backend = backend;
  if (backend == GlBackend::kOsmesa) {
    gl_->InitOsmesa(model->vis.global.offwidth, model->vis.global.offheight);
  } else {
    gl_->InitEgl();
  }
  mjv_defaultScene(&scene_);
  mjv_defaultOption(&option_);
  mjr_defaultContext(&context_);
  mjv_makeScene(model, &scene_, 2000);
  mjr_makeContext(model, &context_, mjFONTSCALE_100);
  mjr_setBuffer(mjFB_OFFSCREEN, &context_);
  if (context_.currentBuffer != mjFB_OFFSCREEN) throw std::runtime_error("MuJoCo offscreen buffer unavailable");
}

Renderer::~Renderer() {
  gl_->MakeCurrent();
  mjr_freeContext(&context_);
  mjv_freeScene(&scene_);
}

void Renderer::Render(const mjModel* model, mjData* data, int camera_id, int width, int height,
                      std::vector<uint8_t>* rgb) {
  if (width <= 0 || height <= 0 || width > context_.offWidth || height > context_.offHeight) {
    throw std::invalid_argument("Renderer: " + std::to_string(width) + "x" + std::to_string(height) +
                                " exceeds the offscreen buffer " + std::to_string(context_.offWidth) + "x" +
                                std::to_string(context_.offHeight));
  }
  if (camera_id < 0 || camera_id >= model->ncam) throw std::invalid_argument("Renderer: bad camera id");
  const auto t0 = std::chrono::steady_clock::now();
  gl_->MakeCurrent();
  mjvCamera cam;
  mjv_defaultCamera(&cam);
  cam.type = mjCAMERA_FIXED;
  cam.fixedcamid = camera_id;
  mjv_updateScene(model, data, &option_, nullptr, &cam, mjCAT_ALL, &scene_);
  const mjrRect viewport = {0, 0, width, height};
  mjr_render(viewport, &scene_, &context_);
  const size_t row = static_cast<size_t>(width) * 3;
  flip_.resize(row * height);
  mjr_readPixels(flip_.data(), nullptr, viewport, &context_);
  // OpenGL rows run bottom-up.
  rgb->resize(row * height);
  for (int r = 0; r < height; ++r) std::memcpy(rgb->data() + r * row, flip_.data() + (height - 1 - r) * row, row);
  seconds_ += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace stwam::sim
