/* A stand-in for an ONNX Runtime library too old for ctdg-infer's ort (API 31): it exports
 * OrtGetApiBase as the real library does, and reports version 1.20.0. The tests compile it
 * with the system C compiler and expect a refusal naming both versions. */
#include <stddef.h>

typedef struct {
    const void *(*GetApi)(unsigned version);
    const char *(*GetVersionString)(void);
} OrtApiBase;

static const void *get_api(unsigned version) {
    (void)version;
    return NULL;
}

static const char *version_string(void) { return "1.20.0"; }

static const OrtApiBase base = {get_api, version_string};

const OrtApiBase *OrtGetApiBase(void) { return &base; }
