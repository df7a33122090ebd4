/* Caps the ISA of Mitsuba's Embree, for the AVX2 proxy of isomitsuba.isa.
 *
 * Mitsuba 3.9.1 links libembree3.so with Embree's API in namespace mitsuba and creates
 * its device with a fixed configuration ("threads=N,user_threads=N"); Embree then
 * picks the widest ISA the CPU has (AVX-512 on an AVX-512 machine). Preloaded
 * (LD_PRELOAD) into a process, this library defines mitsuba::rtcNewDevice, which
 * libmitsuba's call resolves to first, and appends ISOMITSUBA_EMBREE_CONFIG (e.g.
 * "max_isa=avx2") to the configuration before calling Embree's own. What Embree
 * received is kept in isomitsuba_embree_config, so that a process can check it
 * (isomitsuba.isa.embree_config). Built on demand by isomitsuba.isa (cc -shared).
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>

typedef void *(*new_device_fn)(const char *);

/* The configuration string of the last device created ("" before the first) */
char isomitsuba_embree_config[1024] = "";

void *_ZN7mitsuba12rtcNewDeviceEPKc(const char *config) {
    static new_device_fn real = 0;
    if (!real) {
        /* libembree3 is loaded privately (RTLD_LOCAL) by the Python extension, so
           RTLD_NEXT does not see it: look it up by its soname, already loaded */
        void *embree = dlopen("libembree3.so", RTLD_NOLOAD | RTLD_LAZY);
        real = (new_device_fn) dlsym(embree ? embree : RTLD_NEXT,
                                     "_ZN7mitsuba12rtcNewDeviceEPKc");
        if (!real) {
            fprintf(stderr, "isomitsuba embree_isa: Embree's rtcNewDevice not found\n");
            abort();
        }
    }
    const char *extra = getenv("ISOMITSUBA_EMBREE_CONFIG");
    if (!config)
        config = "";
    if (extra && *extra)
        snprintf(isomitsuba_embree_config, sizeof isomitsuba_embree_config, "%s%s%s",
                 config, *config ? "," : "", extra);
    else
        snprintf(isomitsuba_embree_config, sizeof isomitsuba_embree_config, "%s", config);
    return real(isomitsuba_embree_config);
}
